"""The world model's latent as what the exploration policies read (paper Appendix C, "Active Probing Skills":
``pi(a | s_t, z)`` with ``s_t`` from the RSSM encoder ``q(s_t | o_t, h_t, a_{t-1})``, the world model and encoders
fixed during skill learning).

:class:`WorldModelLatent` is a TorchRL ``Transform`` that runs the RSSM posterior along each episode while an env
steps: at reset ``h_0 = 0`` and ``s_0 ~ q(h_0, e(o_0))`` (as the DreamerV3 collection policy starts), at every step
``h_{t+1} = f(s_t, h_t, a_t)`` (the prior's recurrent update) and ``s_{t+1} ~ q(h_{t+1}, e(o_{t+1}))``. It writes
``"wm_latent"`` = ``[posterior class probabilities of s, h]`` (the features :func:`~.wm_probes.posterior_features`
probes) and carries the sampled ``s`` and ``h`` in the tensordict (``("wm_state", "state" | "belief")``, part of
the observation spec like a recurrent policy's state, so collectors carry them and a partial reset restarts only
the envs that reset). It runs without gradients: skill losses never reach the world model.

:class:`LatentWorldModel` pairs it with the :class:`~mist_torchrl.policies.adaptation.WorldModelAdapter` that trains that
world model (DreamerV3's model loss only) on the batches the explorer trains on, ``updates_per_frame`` updates per
env step. A :class:`~.library.SkillLibrary` or :class:`~.library.DisagreementExplorer` built with
``latent=LatentWorldModel(...)`` reads ``"wm_latent"`` instead of ``"observation"``.

The explorer's replay keeps the latent computed when a step was collected (as the world model was then); it is not
recomputed when the world model moves on.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from mist_torchrl import keys
from mist_torchrl.policies.adaptation import WorldModelAdapter

__all__ = ["LATENT", "LATENT_STATE", "LatentWorldModel", "WorldModelLatent"]

LATENT, LATENT_STATE = keys.WM_LATENT, keys.WM_STATE


class WorldModelLatent(Transform):
    """Writes the world model's posterior latent of each observation under ``out_key`` (see the module docstring).

    Args:
        parts: the world model (:class:`~mist_torchrl.world_model.DreamerV3Parts`: its ``encoder``,
            ``posterior_net``, ``prior_net`` and ``obs_key``); held, not copied, so it follows the model's training.

    Keyword Args:
        out_key: where the latent goes. Default: ``"wm_latent"``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> td = TransformedEnv(env, WorldModelLatent(parts)).rollout(3)  # doctest: +SKIP
        >>> td["wm_latent"].shape[-1] == parts.state_dim + parts.belief_dim  # doctest: +SKIP
        True
    """

    def __init__(self, parts, *, out_key: str = LATENT):
        for name in ("encoder", "posterior_net", "prior_net"):
            if getattr(parts, name, None) is None:
                raise ValueError(f"WorldModelLatent needs the world model's {name} "
                                 "(DreamerV3Parts from make_dreamer_v3)")
        self.obs_key, self.out_key = parts.obs_key, out_key
        self._state_key, self._belief_key = (LATENT_STATE, "state"), (LATENT_STATE, "belief")
        super().__init__(in_keys=[self.obs_key], out_keys=[out_key, self._state_key, self._belief_key])
        self.encoder, self.posterior, self.prior = parts.encoder, parts.posterior_net, parts.prior_net
        self.state_dim, self.belief_dim = int(parts.state_dim), int(parts.belief_dim)

    @property
    def dim(self) -> int:
        """Features of the latent: ``state_dim + belief_dim``."""
        return self.state_dim + self.belief_dim

    def _device(self) -> torch.device:
        return next(self.encoder.parameters()).device

    @torch.no_grad()
    def _posterior(self, observation: torch.Tensor, belief: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits, state = self.posterior(belief, self.encoder(observation))
        return state, torch.cat([torch.softmax(logits.float(), -1).flatten(-2), belief], -1)

    def _write(self, out: TensorDictBase, state, belief, latent) -> TensorDictBase:
        device = out.device if out.device is not None else state.device
        out.set(self.out_key, latent.to(device))
        out.set(self._state_key, state.to(device))
        out.set(self._belief_key, belief.to(device))
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # Every row starts here; on a partial reset TorchRL keeps the rows that did not reset
        # (``_update_during_reset`` merges by the ``"_reset"`` mask), so their latent carries on.
        device = self._device()
        observation = tensordict_reset.get(self.obs_key).to(device)
        belief = torch.zeros(*observation.shape[:-1], self.belief_dim, device=device)
        state, latent = self._posterior(observation, belief)
        return self._write(tensordict_reset, state, belief, latent)

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        device = self._device()
        state = tensordict.get(self._state_key).to(device)
        belief = tensordict.get(self._belief_key).to(device)
        _, _, belief = self.prior(state, belief, tensordict.get(keys.ACTION).to(device).float())
        state, latent = self._posterior(next_tensordict.get(self.obs_key).to(device), belief)
        return self._write(next_tensordict, state, belief, latent)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("WorldModelLatent keeps a per-episode recurrent state: append it to an env; it cannot be "
                           "applied to a lone tensordict")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch, device = observation_spec.shape, observation_spec.device
        observation_spec[self.out_key] = Unbounded((*batch, self.dim), device=device, dtype=torch.float32)
        observation_spec[self._state_key] = Unbounded((*batch, self.state_dim), device=device, dtype=torch.float32)
        observation_spec[self._belief_key] = Unbounded((*batch, self.belief_dim), device=device, dtype=torch.float32)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dim={self.dim}, out_key={self.out_key!r})"


class LatentWorldModel:
    """A world model that an explorer reads through :class:`WorldModelLatent` and that trains alongside it.

    Args:
        parts: the world model (:class:`~mist_torchrl.world_model.DreamerV3Parts`); trained in place.

    Keyword Args:
        updates_per_frame: world-model updates per env step passed to :meth:`train_on` (> 0).
        batch_size, seq_len, size, model_lr, device: the :class:`~mist_torchrl.policies.adaptation.WorldModelAdapter`
            (sequences per update, steps per sequence, transitions kept, Adam-style step size, device).

    The batches passed to :meth:`train_on` must carry trajectory ids distinct from every earlier batch's
    (``("collector", "traj_ids")``, as :class:`~.collection.ExplorationData` numbers them), so that no training
    sequence spans two episodes.
    """

    def __init__(self, parts, *, updates_per_frame: float, batch_size: int = 16, seq_len: int = 16,
                 size: int = 100_000, model_lr: float = 3e-4, device: torch.device | str = "cpu"):
        if not (isinstance(updates_per_frame, (int, float)) and updates_per_frame > 0):
            raise ValueError(f"updates_per_frame must be a number > 0, got {updates_per_frame!r}")
        self.parts, self.updates_per_frame = parts, float(updates_per_frame)
        self.dim = int(parts.state_dim) + int(parts.belief_dim)  # WorldModelLatent's features
        self.adapter = WorldModelAdapter(parts, batch_size=batch_size, seq_len=seq_len, size=size, model_lr=model_lr,
                                         device=device)
        self._owed = 0.0
        self.losses: list[dict[str, float]] = []

    def make_transform(self) -> WorldModelLatent:
        """A new :class:`WorldModelLatent` on this world model (a TorchRL transform belongs to one env)."""
        return WorldModelLatent(self.parts)

    @property
    def updates(self) -> int:
        return self.adapter.updates

    def train_on(self, batch: TensorDictBase) -> dict[str, float]:
        """Store a batch ``[num_envs, time]`` and take the world-model updates it is owed."""
        self.adapter.extend(batch)
        self._owed += batch.numel() * self.updates_per_frame
        if not self.adapter.ready() or int(self._owed) == 0:
            return {}
        n = int(self._owed)
        self._owed -= n
        terms = self.adapter.update(n)
        if terms:
            self.losses.append(terms)
        return terms
