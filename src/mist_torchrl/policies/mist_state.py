"""MIST states as an observation: a TorchRL ``Transform`` that filters a trained world model online.

Any TorchRL policy (PPO, SAC, ...) can then read what a MIST-WM world model keeps of the task
instead of the raw observation::

    from mist_torchrl.agent import load_agent
    from mist_torchrl.policies.mist_state import MistStateTransform

    parts, _ = load_agent("runs/<date>/<time>/checkpoints")       # a mist_dreamer.py checkpoint
    env = make_env("factored", task="default", num_envs=8)
    env.append_transform(MistStateTransform(parts))              # writes "mist_obs" at every step
    check_env_specs(env)

At each step the transform runs the world model's filter, as DreamerV3's collection policy does:

    reset:  h_0 = 0,                               z_0 = posterior(h_0, encoder(o_0))
    step:   h_{t+1} = prior(z_t, h_t, a_t).belief,  z_{t+1} = posterior(h_{t+1}, encoder(o_{t+1}))
    out:    m (.) [z, h]   (features="mist": the gated mask of the structure; "latent": [z, h] itself)

The recurrent state ``(z, h)`` lives in the tensordict (``("mist", "state")``, ``("mist", "belief")``),
as TorchRL keeps per-env recurrent state: it is part of the observation spec, so collectors carry
it from step to step, and a reset (full or partial, ``"_reset"``) starts it again for the envs
that reset and only those.
"""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from mist_torchrl import keys

__all__ = ["FEATURES", "MIST_OBS", "MistStateTransform"]

MIST_OBS = keys.MIST_OBS
FEATURES = ("mist", "latent")


def _no_draws(device: torch.device):
    """Leave the global random stream as it was (a module whose forward samples, for its deterministic part)."""
    return torch.random.fork_rng(devices=[device] if device.type == "cuda" else [])


class MistStateTransform(Transform):
    """Write the MIST states (or the whole latent) of a trained world model as an observation.

    Args:
        parts: the agent (:class:`~mist_torchrl.world_model.DreamerV3Parts`, e.g. from
            :func:`mist_torchrl.agent.load_agent`). Its encoder, posterior, prior and mask are held
            by reference (and registered, so ``.to()`` and ``state_dict()`` see them): a world model
            that keeps training elsewhere in the same process is read as it is now.

    Keyword Args:
        features: ``"mist"`` (default: the masked latent ``m (.) [z, h]``, zero where the gate is
            closed; needs a MIST-WM agent) or ``"latent"`` (``[z, h]``, for the "whole latent" rows).
        out_key: where the features are written (default ``"mist_obs"``).
        sample: ``False`` (default): ``z`` is the mode of the posterior (one-hot argmax of each
            categorical), so the features are a deterministic function of the episode so far.
            ``True``: ``z`` is sampled, as DreamerV3's collection policy does.
        device: where the world model runs (default: where its encoder is); inputs are moved there
            and outputs back to the env's device.

    The transform computes without gradients (a frozen feature extractor for the policy). The
    observation the world model reads (``parts.obs_key``) stays in the tensordict.
    """

    def __init__(self, parts, *, features: str = "mist", out_key: NestedKey = MIST_OBS, sample: bool = False,
                 device: torch.device | str | None = None):
        if features not in FEATURES:
            raise ValueError(f"features must be one of {', '.join(FEATURES)}, got {features!r}")
        if features == "mist" and parts.structure is None:
            raise ValueError("features='mist' needs a MIST-WM agent (parts.structure is None: a plain DreamerV3 "
                             "world model has no mask); use features='latent'")
        if parts.encoder is None or parts.posterior_net is None or parts.prior_net is None:
            raise ValueError("parts lacks its encoder / posterior / prior; build it with make_dreamer_v3")
        super().__init__(in_keys=[parts.obs_key], out_keys=[out_key])
        self.obs_key, self.out_key, self.features, self.sample = parts.obs_key, out_key, features, sample
        self.state_key, self.belief_key = ("mist", keys.STATE), ("mist", keys.BELIEF)
        self.state_dim, self.belief_dim = parts.state_dim, parts.belief_dim
        self.encoder: nn.Module = parts.encoder
        self.posterior: nn.Module = parts.posterior_net
        self.prior: nn.Module = parts.prior_net
        self.structure = parts.structure if features == "mist" else None
        layout = getattr(parts, "latent_layout", None)
        self.actor_view = None if layout is None else functools.partial(layout.view, parts=parts.actor_parts)
        self._device = torch.device(device) if device is not None else None

    @property
    def model_device(self) -> torch.device:
        return self._device if self._device is not None else next(self.encoder.parameters()).device

    # ----------------------------------------------------------------------------------- filter
    def _posterior(self, belief: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
        embedding = self.encoder(observation)
        if self.sample:
            return self.posterior(belief, embedding)[1]
        # The mode draws no random numbers (RSSMPosteriorV3's forward samples): runs with and without
        # the transform see the same random stream, e.g. the same seeded random-policy reference.
        if hasattr(self.posterior, "_logits"):
            logits = self.posterior._logits(belief, embedding)
        else:
            with _no_draws(belief.device):
                logits = self.posterior(belief, embedding)[0]
        return nn.functional.one_hot(logits.argmax(-1), logits.shape[-1]).to(belief.dtype).flatten(-2)

    def _next_belief(self, state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if hasattr(self.prior, "_update_belief"):  # the GRU step alone: no prior sample drawn
            return self.prior._update_belief(state, belief, action)
        with _no_draws(belief.device):
            return self.prior(state, belief, action)[2]

    def _features(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        if self.structure is None:
            return torch.cat([state, belief], -1)
        if self.actor_view is not None:  # latent="denoised": the mask covers the parts the actor reads
            state, belief = self.actor_view(state, belief)
        return self.structure.masked(state, belief, frozen=True)[0]

    def _write(self, out: TensorDictBase, state: torch.Tensor, belief: torch.Tensor) -> TensorDictBase:
        device = out.device
        features = self._features(state, belief)
        if device is not None:
            state, belief, features = state.to(device), belief.to(device), features.to(device)
        out.set(self.state_key, state)
        out.set(self.belief_key, belief)
        out.set(self.out_key, features)
        return out

    @torch.no_grad()
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # Every row starts again here; on a partial reset TorchRL keeps the rows that did not reset
        # (``_update_during_reset``), so their recurrent state carries on.
        observation = tensordict_reset.get(self.obs_key).to(self.model_device)
        belief = torch.zeros(*observation.shape[: tensordict_reset.ndim], self.belief_dim, device=self.model_device)
        return self._write(tensordict_reset, self._posterior(belief, observation), belief)

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        device = self.model_device
        state, belief = tensordict.get(self.state_key).to(device), tensordict.get(self.belief_key).to(device)
        action = tensordict.get(keys.ACTION).to(device)
        belief = self._next_belief(state, belief, action)
        state = self._posterior(belief, next_tensordict.get(self.obs_key).to(device))
        return self._write(next_tensordict, state, belief)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("MistStateTransform filters over an episode: append it to an env (it needs the "
                           "previous step's latent and action), it cannot be applied to a lone tensordict")

    forward = _call

    # ----------------------------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        device = observation_spec.device
        features = (self.state_dim + self.belief_dim if self.structure is None
                    else self.structure.state_dim + self.structure.belief_dim)
        observation_spec[self.state_key] = Unbounded((*batch, self.state_dim), device=device)
        observation_spec[self.belief_key] = Unbounded((*batch, self.belief_dim), device=device)
        observation_spec[self.out_key] = Unbounded((*batch, features), device=device)
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(features={self.features!r}, out_key={self.out_key!r}, "
                f"sample={self.sample}, dims={self.state_dim}+{self.belief_dim})")
