"""DreamerV3 assembled from TorchRL's own pieces.

:func:`make_dreamer_v3` binds TorchRL's ``RSSMPriorV3`` / ``RSSMPosteriorV3`` /
``RSSMRolloutV3``, ``DreamerV3MLP`` (or ``DreamerV3ImageEncoder`` /
``DreamerV3ImageDecoder`` for pixels), ``SymExpTwoHot`` heads, ``DreamerEnv``
for imagination and the ``DreamerV3ModelLoss`` / ``DreamerV3ActorLoss`` /
``DreamerV3ValueLoss`` / ``DreamerV3Loss`` objectives to tensordict keys
(see :mod:`mist_torchrl.keys`). Nothing here re-implements a TorchRL module.

Time indexing, and the one thing added to TorchRL's wiring
(:class:`FirstObservationPosterior`): a replay slice ``[B, T]`` holds
``observation_t``, ``action_t`` and ``("next", observation_{t+1})``, and
``RSSMRolloutV3`` encodes only the ``next`` observations. With its default
``reset_key="is_init"`` it zeroes state, belief *and action* at an episode's first
step, so the first observation of every episode is never encoded and its action is
dropped, while the collection policy does encode it (``state_0 = q(h=0, o_0)``) and
acts on it. Here slices never cross an episode (the replay's ``SliceSampler`` cuts
at trajectory boundaries), the rollout runs with ``reset_key=None``, and
:class:`FirstObservationPosterior` starts every slice exactly as the policy starts
an episode: ``belief_0 = 0``, ``state_0 = q(belief_0, encode(observation_0))``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based.dreamer import DreamerEnv
from torchrl.modules import (
    DreamerV3ImageDecoder,
    DreamerV3ImageEncoder,
    DreamerV3MLP,
    RSSMPosteriorV3,
    RSSMPriorV3,
    RSSMRolloutV3,
    SymExpTwoHot,
    WorldModelWrapper,
)
from torchrl.modules.distributions.continuous import TanhNormal
from torchrl.objectives import DreamerV3ActorLoss, DreamerV3Loss, DreamerV3ModelLoss, DreamerV3ValueLoss
from torchrl.objectives.utils import SoftUpdate, ValueEstimators

from mist_torchrl import keys
from mist_torchrl.world_model.blocks import latent_blocks, make_independent_blocks
from mist_torchrl.world_model.latents import latent_networks, latent_setup, latent_wiring
from mist_torchrl.world_model.networks import DreamerActorNet, KeyedModule, VectorDecoder, VectorEncoder

__all__ = ["DreamerActorNet", "DreamerCollectionPolicy", "DreamerV3Parts", "FirstObservationPosterior", "ImaginationEnv",
           "KeyedModule", "VectorDecoder", "VectorEncoder", "make_actor_value", "make_dreamer_v3", "make_imagination_env",
           "make_losses", "make_observation_codec", "make_reward_continue_heads", "make_rssm", "make_world_model",
           "policy_sequence"]


def policy_sequence(*, encoder: nn.Module, posterior: RSSMPosteriorV3, actor: ProbabilisticTensorDictSequential,
                    prior: RSSMPriorV3, obs_key: str) -> TensorDictSequential:
    """The collection policy as a ``TensorDictSequential`` of TorchRL modules (one ``TensorDictModule`` per network).

    :class:`DreamerCollectionPolicy` computes the same in one module; this form is kept as its reference
    (tests compare the two) and as the baseline of ``benchmarks/suite_throughput.py``. It runs the same
    networks (``actor``'s :class:`KeyedModule` entries become ``TensorDictModule`` wrappers of their network)
    and writes ``"action_log_prob"`` when ``actor`` does.
    """
    actor = ProbabilisticTensorDictSequential(*(
        TensorDictModule(m.module, in_keys=m.in_keys, out_keys=m.out_keys) if isinstance(m, KeyedModule) else m
        for m in actor.module))
    return TensorDictSequential(
        TensorDictModule(encoder, in_keys=[obs_key], out_keys=[keys.ENCODED]),
        TensorDictModule(posterior, in_keys=[keys.BELIEF, keys.ENCODED], out_keys=["_", keys.STATE]),
        actor,
        TensorDictModule(prior, in_keys=[keys.STATE, keys.BELIEF, keys.ACTION], out_keys=["_", "_", ("next", keys.BELIEF)]),
    )


class DreamerCollectionPolicy(TensorDictModuleBase):
    """The recurrent policy that collects and evaluates: ``(obs, belief) -> action, ("next", belief)``.

    ``e = encoder(obs)``, ``z ~ q(belief, e)`` (``"state"``), ``a ~ actor(z, belief)``, then the prior's
    belief update ``h' = f(z, belief, a)`` (``("next", "belief")``; the prior's own sample is drawn and
    dropped, as TorchRL's ``RSSMPriorV3`` forward does). The same networks, calls, random draws and output
    keys as :func:`policy_sequence`, the ``TensorDictSequential`` of one ``TensorDictModule`` per network,
    in one module: at collection batch sizes (8 envs) those wrappers' key handling cost more than the
    networks. The actor is a TorchRL ``ProbabilisticTensorDictSequential`` (its modules shared with the
    actor loss's), run as is, so the exploration type (``set_exploration_type``) decides the action as
    before; :func:`make_dreamer_v3` gives it one that skips ``"action_log_prob"``.

    Keyword Args:
        encoder: observation -> embedding.
        posterior: ``RSSMPosteriorV3``, ``(belief, embedding) -> (logits, state)``.
        actor: the actor, reading ``"state"`` / ``"belief"`` and writing ``"action"``.
        prior: ``RSSMPriorV3``, ``(state, belief, action) -> (logits, state, belief)``.
        obs_key: the observation key.
    """

    def __init__(self, *, encoder: nn.Module, posterior: RSSMPosteriorV3, actor: ProbabilisticTensorDictSequential,
                 prior: RSSMPriorV3, obs_key: str):
        super().__init__()
        self.encoder, self.posterior, self.actor, self.prior = encoder, posterior, actor, prior
        self.obs_key = obs_key
        self.in_keys = [obs_key, keys.BELIEF]
        self.out_keys = [keys.ENCODED, keys.STATE, *[k for k in actor.out_keys if k != keys.STATE],
                         ("next", keys.BELIEF)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        belief = tensordict.get(keys.BELIEF)
        encoded = self.encoder(tensordict.get(self.obs_key))
        _, state = self.posterior(belief, encoded)
        tensordict.set(keys.ENCODED, encoded)
        tensordict.set(keys.STATE, state)
        tensordict = self.actor(tensordict)
        _, _, next_belief = self.prior(state, belief, tensordict.get(keys.ACTION))
        tensordict.set(("next", keys.BELIEF), next_belief)
        return tensordict


class FirstObservationPosterior(TensorDictModuleBase):
    """Start each ``[*B, T]`` slice as the policy starts an episode.

    Writes ``belief[..., 0, :] = 0`` and ``state[..., 0, :] = q(0, encode(obs[..., 0]))``,
    leaving later steps untouched (the rollout overwrites them). Use it before an
    ``RSSMRolloutV3`` built with ``reset_key=None`` on slices that do not cross an
    episode boundary; see the module docstring for why.

    Args:
        encoder (nn.Module): observation -> embedding (the world model's encoder).
        posterior (RSSMPosteriorV3): the world model's posterior network.
        obs_key (NestedKey): root observation key.
    """

    def __init__(self, encoder: nn.Module, posterior: RSSMPosteriorV3, *, obs_key: str):
        super().__init__()
        self.encoder, self.posterior = encoder, posterior
        self.obs_key = obs_key
        self.in_keys = [obs_key, keys.STATE, keys.BELIEF]
        self.out_keys = [keys.STATE, keys.BELIEF]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs0 = tensordict.get(self.obs_key)[(slice(None),) * (tensordict.ndim - 1) + (0,)]
        state, belief = tensordict.get(keys.STATE), tensordict.get(keys.BELIEF)
        belief0 = belief.new_zeros(belief[..., 0, :].shape)
        _, state0 = self.posterior(belief0, self.encoder(obs0))
        tensordict.set(keys.STATE, torch.cat([state0.unsqueeze(-2), state[..., 1:, :]], -2))
        tensordict.set(keys.BELIEF, torch.zeros_like(belief))
        return tensordict


class ImaginationEnv(DreamerEnv):
    """TorchRL's ``DreamerEnv`` whose reset hands back the start states on the env's device.

    ``DreamerV3Loss`` builds the imagination's start tensordict without a device, and ``EnvBase.reset`` returns
    its input updated in place, so TorchRL's rollout moves it to the env's device at its first step, where
    tensordict's ``to`` synchronises every available device (``_sync_all``): ``torch.compile`` cannot trace that,
    and a compiled imagination loss (``compile_networks(losses=True)``) would break its graph there. Here the
    input gets the env's device before the reset (no copy on the same device, no sync). The values are those of
    ``DreamerEnv``."""

    def reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and self.device is not None and tensordict.device != self.device:
            tensordict = tensordict.to(self.device, non_blocking=True)  # non_blocking: no device sync
        return super().reset(tensordict, **kwargs)


@dataclass
class DreamerV3Parts:
    """Everything :func:`make_dreamer_v3` builds, by role."""

    world_model: TensorDictSequential  # replay slice -> posterior, reconstructions, reward logits
    policy: DreamerCollectionPolicy  # collection/eval policy on real observations (recurrent)
    actor: ProbabilisticTensorDictSequential  # (state, belief) -> action
    value: TensorDictSequential  # (state, belief) -> state_value
    imagination_env: ImaginationEnv  # TorchRL's DreamerEnv
    loss: DreamerV3Loss  # sum of every loss_* term is the learner objective
    target_updater: SoftUpdate
    state_dim: int
    belief_dim: int
    obs_key: str
    structure: object = None  # MistStructure when the MIST switches are on
    latent_blocks: torch.Tensor | None = None  # block index of each [state, belief] coordinate (block latents)
    encoder: nn.Module | None = None  # observation -> embedding
    posterior_net: RSSMPosteriorV3 | None = None
    prior_net: RSSMPriorV3 | None = None  # (state, belief, action) -> (prior logits, prior state, next belief)
    spec: dict | None = None  # the agent spec it was built from (mist_torchrl.agent.make_agent)
    latent_layout: object = None  # DenoisedLayout of latent="denoised" / "repo" (world_model/latents.py); None: stock
    actor_parts: str | None = None  # a parted latent: the parts the actor and value read ("x" or "xy")

    def actor_view(self, state: torch.Tensor, belief: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The part of ``(state, belief)`` the actor, the value and the MIST structure read: all of it on the stock
        latent, the ``actor_parts`` of a parted one."""
        if self.latent_layout is None:
            return state, belief
        return self.latent_layout.view(state, belief, self.actor_parts)

    @torch.no_grad()
    def posterior_probs(self, observation: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        """Posterior class probabilities ``[.., state_dim]`` of ``z`` (what the sampled ``state`` is drawn from)."""
        logits, _ = self.posterior_net(belief, self.encoder(observation))
        return torch.softmax(logits.float(), -1).flatten(-2)

    def sample_template(self, batch: int, time: int, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """Zero ``state`` / ``belief`` entries to add to a ``[batch, time]`` replay sample."""
        return {
            keys.STATE: torch.zeros(batch, time, self.state_dim, device=device),
            keys.BELIEF: torch.zeros(batch, time, self.belief_dim, device=device),
        }


# The builders make_dreamer_v3 composes, in the order it calls them: observation codec, RSSM, reward and
# continuation heads, world model, actor and value, imagination env, losses. That is the order the networks draw
# their initial weights from the global RNG (the decoder is built with the encoder, before the RSSM, as it always
# was), so a seed gives the same agent as before the builders were split out; keep it when changing them.


def make_observation_codec(
    *, obs_shape: tuple[int, ...], feat_dim: int, obs_embed_dim: int, mlp_layers: int, hidden_dim: int,
    norm_eps: float, cnn_depth: int, cnn_mults: tuple[int, ...],
) -> tuple[nn.Module, nn.Module]:
    """``(encoder, decoder)``: observation -> embedding, ``(state, belief)`` -> reconstruction.

    A ``[C, H, W]`` ``obs_shape`` gets TorchRL's ``DreamerV3ImageEncoder`` (plus a linear map to
    ``obs_embed_dim``) and ``DreamerV3ImageDecoder``; a vector one a :class:`VectorEncoder` /
    :class:`VectorDecoder` pair (``DreamerV3MLP`` on symlog observations). The decoder reads the
    ``feat_dim = state_dim + belief_dim`` features. The encoder is created first, then the decoder.
    """
    if len(obs_shape) == 3:
        conv = DreamerV3ImageEncoder(in_channels=obs_shape[0], depth=cnn_depth, mults=tuple(cnn_mults), norm_eps=norm_eps)
        encoder = nn.Sequential(conv, nn.Linear(conv.output_features(tuple(obs_shape)), obs_embed_dim))
        decoder = DreamerV3ImageDecoder(
            feat_dim, image_shape=tuple(obs_shape), depth=cnn_depth, mults=tuple(cnn_mults), norm_eps=norm_eps
        )
        return encoder, decoder
    mlp = {"depth": mlp_layers, "num_cells": hidden_dim, "norm_eps": norm_eps}
    return VectorEncoder(obs_shape[-1], obs_embed_dim, **mlp), VectorDecoder(feat_dim, obs_shape[-1], **mlp)


def make_rssm(
    *, action_dim: int, hidden_dim: int, rnn_hidden_dim: int, num_categoricals: int, num_classes: int,
    obs_embed_dim: int, unimix: float, recurrent_model: str, num_blocks: int, norm_eps: float,
    independent_blocks: bool = False,
) -> tuple[RSSMPriorV3, RSSMPosteriorV3]:
    """``(prior, posterior)``: TorchRL's ``RSSMPriorV3`` and ``RSSMPosteriorV3`` (prior created first).

    ``independent_blocks``: factorise both into ``num_blocks`` independent blocks, in place
    (:func:`~mist_torchrl.world_model.blocks.make_independent_blocks`).
    """
    sizes = {"hidden_dim": hidden_dim, "rnn_hidden_dim": rnn_hidden_dim, "num_categoricals": num_categoricals,
                 "num_classes": num_classes, "unimix": unimix, "norm_eps": norm_eps}
    prior_net = RSSMPriorV3(action_shape=torch.Size([action_dim]), action_dim=action_dim,
                            recurrent_model=recurrent_model, num_blocks=num_blocks, **sizes)
    posterior_net = RSSMPosteriorV3(obs_embed_dim=obs_embed_dim, use_rms_norm=True, **sizes)
    if independent_blocks:
        make_independent_blocks(prior_net, posterior_net, num_blocks=num_blocks)
    return prior_net, posterior_net


def make_reward_continue_heads(
    *, feat_dim: int, num_reward_bins: int, hidden_dim: int, norm_eps: float,
) -> tuple[DreamerV3MLP, SymExpTwoHot, DreamerV3MLP]:
    """``(reward_net, reward_decoder, continuation_net)``: one-layer ``DreamerV3MLP`` heads on the
    ``(state, belief)`` features (reward logits over ``num_reward_bins`` two-hot bins, created first, and one
    continuation logit), and the ``SymExpTwoHot`` decoding of the reward logits."""
    mlp = {"depth": 1, "num_cells": hidden_dim, "norm_eps": norm_eps}
    reward_net = DreamerV3MLP(feat_dim, num_reward_bins, outscale=0.0, **mlp)
    return reward_net, SymExpTwoHot(num_reward_bins), DreamerV3MLP(feat_dim, 1, **mlp)


def make_world_model(
    *, encoder: nn.Module, decoder: nn.Module, prior_net: RSSMPriorV3, posterior_net: RSSMPosteriorV3,
    reward_net: nn.Module, reward_decoder: nn.Module | None, continuation_net: nn.Module, obs_key: str,
) -> TensorDictSequential:
    """The world model on a replay slice ``[B, T]``: :class:`FirstObservationPosterior`, the encoder on the
    ``next`` observations, TorchRL's ``RSSMRolloutV3`` (``reset_key=None``; see the module docstring), then
    the decoder (``("next", "reco_" + obs_key)``), reward and continuation heads on the posterior.

    ``reward_decoder=None`` (``latent="denoised"``): ``reward_net`` is an
    :class:`~mist_torchrl.world_model.denoised.AdditiveReward`, writing the predicted reward ``r_x + r_y``
    (``("next", "reward")``) and its parts (``("next", "reward_x")`` / ``("next", "reward_y")``), no logits."""
    nxt = lambda k: ("next", k)
    rollout = RSSMRolloutV3(
        TensorDictModule(prior_net, in_keys=[keys.STATE, keys.BELIEF, keys.ACTION],
                         out_keys=[nxt("prior_logits"), nxt(keys.STATE), nxt(keys.BELIEF)]),
        TensorDictModule(posterior_net, in_keys=[nxt(keys.BELIEF), nxt(keys.ENCODED)],
                         out_keys=[nxt("posterior_logits"), nxt(keys.STATE)]),
        reset_key=None,  # slices never cross episodes; FirstObservationPosterior starts them
    )
    latent = [nxt(keys.STATE), nxt(keys.BELIEF)]
    if reward_decoder is None:
        reward_heads = [KeyedModule(reward_net, in_keys=latent,
                                    out_keys=[nxt(keys.REWARD), nxt("reward_x"), nxt("reward_y")])]
    else:
        reward_heads = [KeyedModule(reward_net, in_keys=latent, out_keys=[nxt("reward_logits")]),
                        KeyedModule(reward_decoder, in_keys=[nxt("reward_logits")], out_keys=[nxt(keys.REWARD)])]
    return TensorDictSequential(
        FirstObservationPosterior(encoder, posterior_net, obs_key=obs_key),
        KeyedModule(encoder, in_keys=[nxt(obs_key)], out_keys=[nxt(keys.ENCODED)]),
        rollout,
        KeyedModule(decoder, in_keys=latent, out_keys=[nxt("reco_" + obs_key)]),
        *reward_heads,
        KeyedModule(continuation_net, in_keys=latent, out_keys=[nxt("continue_pred")]),
    )


def make_actor_value(
    *, state_dim: int, belief_dim: int, action_low: torch.Tensor, action_high: torch.Tensor, structure=None,
    num_value_bins: int, mlp_layers: int, hidden_dim: int, norm_eps: float, policy_min_std: float,
    policy_max_std: float, view: TensorDictModuleBase | None = None, latent_dims: tuple[int, int] | None = None,
) -> tuple[ProbabilisticTensorDictSequential, ProbabilisticTensorDictSequential, TensorDictSequential]:
    """``(actor, acting_actor, value)`` on ``(state, belief)``; the actor network is created before the value's.

    ``actor`` (the actor loss's) writes ``"action"`` and ``"action_log_prob"`` (a ``TanhNormal`` over
    ``[action_low, action_high]``); ``acting_actor``, the same modules without the log-probability, is the
    collection policy's. With a ``structure`` (:class:`~mist_torchrl.structure.MistStructure`) both read only
    the masked latent (``mist_state`` / ``mist_belief``, the mask frozen): the actor registers the mask, so
    weight syncs of the policy carry it, and the value reads it by reference (its slow target copy must not
    hold a mask of its own). Lazy shapes are materialised with one call of each on zeros (the actor draws
    one action there).

    ``view`` (``latent="denoised"``): a :class:`~mist_torchrl.world_model.denoised.LatentView` put first in both,
    so that they (and the mask) read only its part of the latent; ``state_dim`` / ``belief_dim`` are then that
    part's sizes and ``latent_dims`` the whole latent's ``(state_dim, belief_dim)``.
    """
    action_dim = int(action_low.shape[-1])
    if (view is None) != (latent_dims is None):
        raise ValueError("make_actor_value: view and latent_dims go together (a denoised latent's part view)")
    view_prefix = [] if view is None else [view]
    view_keys = {} if view is None else {"state_key": view.out_keys[0], "belief_key": view.out_keys[1]}
    if structure is not None:
        from mist_torchrl.structure.mask import MASKED_BELIEF, MASKED_STATE
        from mist_torchrl.structure.networks import masked_features_module

        if (structure.state_dim, structure.belief_dim, structure.action_dim) != (state_dim, belief_dim, action_dim):
            raise ValueError(
                f"structure sizes (state {structure.state_dim}, belief {structure.belief_dim}, action "
                f"{structure.action_dim}) do not match the model ({state_dim}, {belief_dim}, {action_dim})"
            )
        head_keys = [MASKED_STATE, MASKED_BELIEF]
        actor_prefix = [*view_prefix, masked_features_module(structure, register=True, **view_keys)]
        value_prefix = [*view_prefix, masked_features_module(structure, register=False, **view_keys)]
    elif view is not None:
        head_keys, actor_prefix, value_prefix = list(view.out_keys), [view], [view]
    else:
        head_keys, actor_prefix, value_prefix = [keys.STATE, keys.BELIEF], [], []
    feat_dim = state_dim + belief_dim
    mlp = {"depth": mlp_layers, "num_cells": hidden_dim, "norm_eps": norm_eps}
    actor_params = KeyedModule(
        DreamerActorNet(feat_dim, action_dim, min_std=policy_min_std, max_std=policy_max_std, **mlp),
        in_keys=head_keys,
        out_keys=["loc", "scale"],
    )

    def action_sampler(log_prob: bool) -> ProbabilisticTensorDictModule:
        return ProbabilisticTensorDictModule(
            in_keys=["loc", "scale"],
            out_keys=[keys.ACTION],
            default_interaction_type=InteractionType.RANDOM,
            distribution_class=TanhNormal,
            distribution_kwargs={"low": action_low, "high": action_high},
            return_log_prob=log_prob,
            **({"log_prob_key": "action_log_prob"} if log_prob else {}),
        )

    actor = ProbabilisticTensorDictSequential(*actor_prefix, actor_params, action_sampler(True))
    # The collection policy's actor: the same modules, without the log-probability nothing reads from
    # collected data (the actor loss computes its own from the distribution).
    acting_actor = ProbabilisticTensorDictSequential(*actor_prefix, actor_params, action_sampler(False))
    value = TensorDictSequential(
        *value_prefix,
        KeyedModule(DreamerV3MLP(feat_dim, num_value_bins, outscale=0.0, **mlp), in_keys=head_keys,
                    out_keys=["state_value_logits"]),
        KeyedModule(SymExpTwoHot(num_value_bins), in_keys=["state_value_logits"], out_keys=["state_value"]),
    )
    with torch.no_grad():  # materialise lazy shapes once
        full_state, full_belief = latent_dims or (state_dim, belief_dim)
        probe = TensorDict({keys.STATE: torch.zeros(1, full_state), keys.BELIEF: torch.zeros(1, full_belief)}, [1])
        actor(probe.clone())
        value(probe.clone())
    return actor, acting_actor, value


def make_imagination_env(
    *, prior_net: RSSMPriorV3, reward_net: nn.Module, reward_decoder: nn.Module, state_dim: int, belief_dim: int,
    action_low: torch.Tensor, action_high: torch.Tensor, device: torch.device | str = "cpu",
    reward_model: TensorDictModuleBase | None = None, transition: nn.Module | None = None,
) -> ImaginationEnv:
    """The imagination env: the prior's transition and the world model's own reward head, in TorchRL's
    ``WorldModelWrapper`` (:class:`ImaginationEnv`, a ``DreamerEnv``), with its ``state`` / ``belief``,
    action and reward specs. ``reward_model`` (``latent="denoised"``: ``r_x`` alone) replaces the reward head
    ``reward_decoder(reward_net(state, belief))``; ``transition`` (``latent="repo"``: ``x`` alone) the prior."""
    if reward_model is None:
        reward_model = TensorDictSequential(
            KeyedModule(reward_net, in_keys=[keys.STATE, keys.BELIEF], out_keys=["reward_logits"]),
            KeyedModule(reward_decoder, in_keys=["reward_logits"], out_keys=[keys.REWARD]),
        )
    imagination = WorldModelWrapper(
        KeyedModule(prior_net if transition is None else transition, in_keys=[keys.STATE, keys.BELIEF, keys.ACTION],
                    out_keys=["_", keys.STATE, keys.BELIEF]),
        reward_model,
    )
    env = ImaginationEnv(imagination, prior_shape=torch.Size([state_dim]), belief_shape=torch.Size([belief_dim]),
                         device=device)
    env.observation_spec = Composite({keys.STATE: Unbounded(state_dim), keys.BELIEF: Unbounded(belief_dim)})
    env.state_spec = env.observation_spec.clone()
    env.action_spec = Bounded(action_low, action_high, (int(action_low.shape[-1]),))
    env.reward_spec = Unbounded((1,))
    return env


def make_losses(
    *, world_model: TensorDictSequential, actor: ProbabilisticTensorDictSequential, value: TensorDictSequential,
    imagination_env: ImaginationEnv, continuation_net: nn.Module, obs_key: str, pixels: bool,
    structure_loss=None, num_reward_bins: int, num_value_bins: int, unimix: float, free_bits: float,
    dynamic_loss_weight: float, representation_loss_weight: float, continuation_horizon: float,
    imagination_horizon: int, entropy_bonus: float, use_reinforce: bool, gamma: float, lmbda: float,
    replay_value_loss_weight: float, slow_critic_tau: float, device: torch.device | str = "cpu",
    parted: dict | None = None,
) -> tuple[DreamerV3Loss, SoftUpdate]:
    """``(loss, target_updater)``: TorchRL's ``DreamerV3ModelLoss`` / ``DreamerV3ActorLoss`` (TD(lambda) returns)
    / ``DreamerV3ValueLoss`` under one ``DreamerV3Loss`` (a :class:`~mist_torchrl.structure.MistDreamerV3Loss`
    with the structure terms when ``structure_loss`` is given), on ``device``, and the slow critic's
    ``SoftUpdate``. The continuation model of imagination is ``sigmoid(continuation_net)``.

    ``parted`` (a parted latent, :func:`~mist_torchrl.world_model.latents.latent_wiring`): ``{"model_loss",
    "layout", "actor_parts", ..}``: the model loss is ``model_loss(world_model, **DreamerV3's loss keywords)`` (a
    :class:`~mist_torchrl.world_model.denoised.PartedDreamerV3ModelLoss`: KL priced by part), and the structure
    reads the ``actor_parts`` of the posterior."""
    common = {"num_reward_bins": num_reward_bins, "kl_mode": "separate", "lambda_dynamic": dynamic_loss_weight,
                  "lambda_representation": representation_loss_weight, "unimix": unimix, "lambda_continue": 1.0,
                  "continue_target_scale": 1.0 - 1.0 / continuation_horizon, "reco_symlog": not pixels,
                  # The replay value loss and the reward adversary read the model loss's live posterior.
                  "detach_output": replay_value_loss_weight == 0 and not getattr(structure_loss, "adversary_weight", 0)}
    if parted is None:
        model_loss = DreamerV3ModelLoss(world_model, free_bits=free_bits, **common)
    else:
        model_loss = parted["model_loss"](world_model, **common)
    model_loss.set_keys(pixels=obs_key, reco_pixels="reco_" + obs_key)
    continuation = TensorDictSequential(
        KeyedModule(continuation_net, in_keys=[keys.STATE, keys.BELIEF], out_keys=["continue_logits"]),
        KeyedModule(nn.Sigmoid(), in_keys=["continue_logits"], out_keys=["continuation"]),
    )
    actor_loss = DreamerV3ActorLoss(actor, value, imagination_env, continuation_model=continuation,
                                    imagination_horizon=imagination_horizon, entropy_bonus=entropy_bonus,
                                    use_reinforce=use_reinforce)
    actor_loss.make_value_estimator(ValueEstimators.TDLambda, gamma=gamma, lmbda=lmbda)
    value_loss = DreamerV3ValueLoss(
        value, value_loss="two_hot", num_value_bins=num_value_bins, actor_loss=actor_loss, slow_critic_regularization=1.0
    )
    loss_kwargs = {"replay_value_loss_weight": replay_value_loss_weight, "continuation_horizon": continuation_horizon,
                       "lmbda": lmbda}
    if structure_loss is None:
        loss = DreamerV3Loss(model_loss, actor_loss, value_loss, **loss_kwargs)
    else:
        from mist_torchrl.structure.loss import MistDreamerV3Loss

        view = None if parted is None else functools.partial(parted["layout"].view, parts=parted["actor_parts"])
        loss = MistDreamerV3Loss(model_loss, actor_loss, value_loss, structure_loss, latent_view=view, **loss_kwargs)
    loss = loss.to(device)
    return loss, SoftUpdate(value_loss, tau=slow_critic_tau)


def make_dreamer_v3(
    *, obs_key: str, obs_shape: tuple[int, ...], action_spec: Bounded,
    hidden_dim: int = 64, rnn_hidden_dim: int = 64, num_categoricals: int = 8, num_classes: int = 8,
    obs_embed_dim: int = 64, mlp_layers: int = 2, recurrent_model: str = "block_gru", num_blocks: int = 8,
    unimix: float = 0.01, norm_eps: float = 1e-4, num_reward_bins: int = 255, num_value_bins: int = 255,
    cnn_depth: int = 16, cnn_mults: tuple[int, ...] = (1, 2, 3, 4), policy_min_std: float = 0.1,
    policy_max_std: float = 1.0, imagination_horizon: int = 15, gamma: float = 0.985, lmbda: float = 0.95,
    free_bits: float = 1.0, dynamic_loss_weight: float = 1.0, representation_loss_weight: float = 0.1,
    continuation_horizon: float = 333.0, entropy_bonus: float = 3e-4, use_reinforce: bool = False,
    replay_value_loss_weight: float = 0.3, slow_critic_tau: float = 0.02, independent_blocks: bool = False,
    structure_loss=None, latent: str = "stock", denoised: dict | None = None, repo: dict | None = None,
    device: torch.device | str = "cpu",
) -> DreamerV3Parts:
    """Build a DreamerV3 agent from TorchRL modules and losses.

    Composes :func:`make_observation_codec`, :func:`make_rssm`, :func:`make_reward_continue_heads`,
    :func:`make_world_model`, :func:`make_actor_value`, :func:`make_imagination_env` and :func:`make_losses`.

    Args:
        obs_key: observation key read by the encoder (``"observation"`` for
            vectors, ``"pixels"`` for uint8 ``[C, H, W]`` images).
        obs_shape: shape of one observation.
        action_spec: bounded continuous action spec (its last dim is the action size).
        structure_loss: a :class:`~mist_torchrl.structure.MistStructureLoss`. When given,
            the actor and value read only the masked latent (``mist_state``,
            ``mist_belief``), and ``loss`` is a :class:`~mist_torchrl.structure.MistDreamerV3Loss`.
            Imagined rewards come from the world model's own reward head either way.
            ``None``: plain DreamerV3.
        independent_blocks: factorise the RSSM into ``num_blocks`` independent blocks
            (:func:`~mist_torchrl.world_model.blocks.make_independent_blocks`), so that
            latent coordinates can align with independent factors of the world.
        latent: ``"stock"`` (default, the paper's path): one RSSM. ``"denoised"``: three latent parts with
            their own RSSMs, the KL priced by part (:mod:`mist_torchrl.world_model.denoised`); ``"repo"``: a task
            part ``x`` not trained by the decoder, its KL held under a budget (:mod:`mist_torchrl.world_model.repo`);
            vectors only.
        denoised, repo: their options (:func:`~mist_torchrl.world_model.denoised.denoised_options`,
            :func:`~mist_torchrl.world_model.repo.repo_options`).
        The rest are DreamerV3 sizes and loss hyperparameters (DreamerV3 paper
        names); ``mlp_layers`` is the depth of every MLP head.

    Returns:
        DreamerV3Parts: world model, policy, actor, value, imagination env, loss.

    Examples:
        >>> from mist_torchrl.envs import FactoredPOMDPEnv
        >>> env = FactoredPOMDPEnv("default", num_envs=2)
        >>> parts = make_dreamer_v3(obs_key="observation", obs_shape=(32,),
        ...                         action_spec=env.action_spec, hidden_dim=16, rnn_hidden_dim=16,
        ...                         num_categoricals=4, num_classes=4, obs_embed_dim=16)
        >>> sorted(k for k in parts.loss.in_keys if isinstance(k, str))[:3]
        ['action', 'belief', 'is_init']
    """
    action_dim = int(action_spec.shape[-1])
    low, high = (bound.reshape(-1, action_dim)[0].to(device) for bound in (action_spec.space.low, action_spec.space.high))
    layout, options = latent_setup(latent=latent, denoised=denoised, repo=repo, obs_shape=obs_shape,
                                   free_bits=free_bits, independent_blocks=independent_blocks,
                                   num_categoricals=num_categoricals, num_classes=num_classes,
                                   rnn_hidden_dim=rnn_hidden_dim)
    state_dim, belief_dim = ((num_categoricals * num_classes, rnn_hidden_dim) if layout is None
                             else (layout.state_dim, layout.belief_dim))
    feat_dim = state_dim + belief_dim
    sizes = {"hidden_dim": hidden_dim, "norm_eps": norm_eps}
    encoder, decoder = make_observation_codec(obs_shape=obs_shape, feat_dim=feat_dim, obs_embed_dim=obs_embed_dim,
                                              mlp_layers=mlp_layers, cnn_depth=cnn_depth, cnn_mults=cnn_mults, **sizes)
    rssm = dict(action_dim=action_dim, obs_embed_dim=obs_embed_dim, unimix=unimix, recurrent_model=recurrent_model,
                num_blocks=num_blocks, **sizes)
    if layout is None:
        prior_net, posterior_net = make_rssm(rnn_hidden_dim=rnn_hidden_dim, num_categoricals=num_categoricals,
                                             num_classes=num_classes, independent_blocks=independent_blocks, **rssm)
        reward_net, reward_decoder, continuation_net = make_reward_continue_heads(
            feat_dim=feat_dim, num_reward_bins=num_reward_bins, **sizes)
    else:
        decoder, prior_net, posterior_net, reward_net, reward_decoder, continuation_net = latent_networks(
            latent, layout, decoder=decoder, num_reward_bins=num_reward_bins, **rssm)
    world_model = make_world_model(encoder=encoder, decoder=decoder, prior_net=prior_net, posterior_net=posterior_net,
                                   reward_net=reward_net, reward_decoder=reward_decoder,
                                   continuation_net=continuation_net, obs_key=obs_key)
    structure = structure_loss.structure if structure_loss is not None else None
    view, imagination_reward, imagination_prior, parted = latent_wiring(
        latent, layout, options, reward_net=reward_net, prior_net=prior_net, state_dim=state_dim,
        belief_dim=belief_dim, free_bits=free_bits)
    actor, acting_actor, value = make_actor_value(
        action_low=low, action_high=high, structure=structure, num_value_bins=num_value_bins, mlp_layers=mlp_layers,
        policy_min_std=policy_min_std, policy_max_std=policy_max_std, **view, **sizes)
    policy = DreamerCollectionPolicy(encoder=encoder, posterior=posterior_net, actor=acting_actor, prior=prior_net,
                                     obs_key=obs_key)
    imagination_env = make_imagination_env(prior_net=prior_net, reward_net=reward_net, reward_decoder=reward_decoder,
                                           state_dim=state_dim, belief_dim=belief_dim, action_low=low,
                                           action_high=high, device=device, reward_model=imagination_reward,
                                           transition=imagination_prior)
    loss, target_updater = make_losses(
        world_model=world_model, actor=actor, value=value, imagination_env=imagination_env,
        continuation_net=continuation_net, obs_key=obs_key, pixels=len(obs_shape) == 3, structure_loss=structure_loss,
        num_reward_bins=num_reward_bins, num_value_bins=num_value_bins, unimix=unimix, free_bits=free_bits,
        dynamic_loss_weight=dynamic_loss_weight, representation_loss_weight=representation_loss_weight,
        continuation_horizon=continuation_horizon, imagination_horizon=imagination_horizon,
        entropy_bonus=entropy_bonus, use_reinforce=use_reinforce, gamma=gamma, lmbda=lmbda,
        replay_value_loss_weight=replay_value_loss_weight, slow_critic_tau=slow_critic_tau, device=device,
        parted=parted)
    return DreamerV3Parts(
        world_model=world_model, policy=policy.to(device), actor=actor, value=value, imagination_env=imagination_env,
        loss=loss, target_updater=target_updater, state_dim=state_dim, belief_dim=belief_dim, obs_key=obs_key,
        structure=structure, encoder=encoder, posterior_net=posterior_net, prior_net=prior_net,
        latent_blocks=(latent_blocks(state_dim=state_dim, belief_dim=rnn_hidden_dim, num_blocks=num_blocks)
                       if independent_blocks else None),
        latent_layout=layout, actor_parts=None if layout is None else options["actor_input"],
    )
