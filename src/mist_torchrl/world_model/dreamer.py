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
from torchrl.objectives import (
    DreamerV3ActorLoss,
    DreamerV3Loss,
    DreamerV3ModelLoss,
    DreamerV3ValueLoss,
    categorical_kl_terms,
    symexp,
    symlog,
    two_hot_cross_entropy,
)
from torchrl.objectives.utils import SoftUpdate, ValueEstimators

from mist_torchrl import keys
from mist_torchrl.world_model.blocks import (
    latent_blocks,
    make_block_dependencies,
    make_independent_blocks,
    split_dependencies,
)

__all__ = ["DreamerActorNet", "DreamerCollectionPolicy", "DreamerV3Parts", "FirstObservationPosterior", "ImaginationEnv",
           "KeyedModule", "LatentPart", "SplitModelLoss", "VectorEncoder", "make_dreamer_v3", "policy_sequence"]


class LatentPart(nn.Module):
    """Run ``net(state, belief)`` on the task part of a split latent, or with the task part detached.

    The task part is the leading ``state_dim`` / ``belief_dim`` coordinates of ``state`` / ``belief``
    (the first blocks of :func:`~mist_torchrl.world_model.blocks.split_dependencies`).

    Args:
        net: the head, called as ``net(state, belief)``.
        state_dim, belief_dim: sizes of the task part.
        mode: ``"task"``: ``net`` reads only the task part; ``"detach_task"``: ``net`` reads the whole
            latent, with no gradient into the task part (a decoder that may use the task part's
            content but never asks it to encode anything).
    """

    def __init__(self, net: nn.Module, *, state_dim: int, belief_dim: int, mode: str):
        super().__init__()
        if mode not in ("task", "detach_task"):
            raise ValueError(f"mode must be 'task' or 'detach_task', got {mode!r}")
        self.net, self.state_dim, self.belief_dim, self.mode = net, state_dim, belief_dim, mode

    def forward(self, state: torch.Tensor, belief: torch.Tensor):
        s, b = self.state_dim, self.belief_dim
        if self.mode == "task":
            return self.net(state[..., :s], belief[..., :b])
        return self.net(torch.cat([state[..., :s].detach(), state[..., s:]], -1),
                        torch.cat([belief[..., :b].detach(), belief[..., b:]], -1))


class VectorEncoder(nn.Module):
    """``DreamerV3MLP`` on symlog-squashed vector observations."""

    def __init__(self, in_features: int, out_features: int, *, depth: int, num_cells: int, norm_eps: float):
        super().__init__()
        self.mlp = DreamerV3MLP(in_features, out_features, depth=depth, num_cells=num_cells, norm_eps=norm_eps)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.mlp(symlog(observation))


class VectorDecoder(nn.Module):
    """``DreamerV3MLP`` predicting symlog observations, decoded with ``symexp``."""

    def __init__(self, in_features: int, out_features: int, *, depth: int, num_cells: int, norm_eps: float):
        super().__init__()
        self.mlp = DreamerV3MLP(in_features, out_features, depth=depth, num_cells=num_cells, norm_eps=norm_eps)

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return symexp(self.mlp(state, belief))


class DreamerActorNet(nn.Module):
    """Gaussian actor head: ``(state, belief) -> (loc, scale)`` with a bounded scale."""

    def __init__(
        self, in_features: int, action_dim: int, *, depth: int, num_cells: int, norm_eps: float,
        min_std: float, max_std: float,
    ):
        super().__init__()
        self.backbone = DreamerV3MLP(
            in_features, 2 * action_dim, depth=depth, num_cells=num_cells, outscale=0.01, norm_eps=norm_eps
        )
        self.action_dim, self.min_std, self.max_std = action_dim, min_std, max_std

    def forward(self, state: torch.Tensor, belief: torch.Tensor):
        loc, scale = self.backbone(state, belief).split(self.action_dim, -1)
        return loc, (self.max_std - self.min_std) * torch.sigmoid(scale + 2.0) + self.min_std


class KeyedModule(TensorDictModuleBase):
    """``TensorDictModule`` for a network of tensors in, tensors out: reads ``in_keys``, writes ``out_keys``.

    Writes its outputs with ``tensordict.set`` directly: ``TensorDictModule`` passes every output through
    ``TensorDict.from_any``, which in tensordict 0.14 looks the ``pandas`` package up on the import path
    (``importlib.util.find_spec``) for each plain tensor when pandas is not installed: 35-65 us per
    output measured on 2 CPU cores, as much as the actor head itself on 8 envs.

    An output key ``"_"`` drops that output, as in ``TensorDictModule``.
    """

    def __init__(self, module: nn.Module, *, in_keys: list, out_keys: list):
        super().__init__()
        self.module, self.in_keys = module, list(in_keys)
        self._targets = list(out_keys)
        self.out_keys = [k for k in self._targets if k != "_"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        outputs = self.module(*(tensordict.get(k) for k in self.in_keys))
        if isinstance(outputs, torch.Tensor):
            outputs = (outputs,)
        for key, value in zip(self._targets, outputs, strict=True):
            if key != "_":
                tensordict.set(key, value)
        return tensordict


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


FIRST_POSTERIOR_LOGITS = "first_posterior_logits"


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

    def __init__(self, encoder: nn.Module, posterior: RSSMPosteriorV3, *, obs_key: str, write_logits: bool = False):
        super().__init__()
        self.encoder, self.posterior = encoder, posterior
        self.obs_key, self.write_logits = obs_key, write_logits
        self.in_keys = [obs_key, keys.STATE, keys.BELIEF]
        self.out_keys = [keys.STATE, keys.BELIEF] + ([FIRST_POSTERIOR_LOGITS] if write_logits else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs0 = tensordict.get(self.obs_key)[(slice(None),) * (tensordict.ndim - 1) + (0,)]
        state, belief = tensordict.get(keys.STATE), tensordict.get(keys.BELIEF)
        belief0 = belief.new_zeros(belief[..., 0, :].shape)
        logits0, state0 = self.posterior(belief0, self.encoder(obs0))
        if self.write_logits:  # for SplitModelLoss: no KL term of DreamerV3's covers the first step
            # [*B, T, categoricals, classes], a view repeated along time
            tensordict.set(FIRST_POSTERIOR_LOGITS,
                           logits0.unsqueeze(-3).expand(*state.shape[:-1], *logits0.shape[-2:]))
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


class SplitModelLoss(DreamerV3ModelLoss):
    """``DreamerV3ModelLoss`` plus an information bottleneck on the task part of a split latent.

    Adds ``loss_model_task_bottleneck = weight * KL(q(z_task) || sg(p(z_task)))``, summed over the
    task part's categoricals, with no free nats, over every step of the slice, the first one
    included (its prior is the prior head at ``belief = 0``; DreamerV3's own KL terms start at
    the second step). The term trains only the posterior (and the first-step prior head): a bit
    about the observation costs ``weight`` more nats in the task part than in the rest, so the
    task part keeps what its readers (reward, continuation) pay for and leaves the rest of the
    observation (controllable or not, static or not) to the rest part. A Denoised-MDP-style
    split (Wang et al. 2022), where the rest's KL is the cheaper one.

    Args:
        world_model, **kwargs: as ``DreamerV3ModelLoss``.
        prior_net: the RSSM prior (its ``rnn_to_prior_projector`` gives the first-step prior).
        task_categoricals: leading categoricals of ``z`` that form the task part.
        task_kl_weight: the bottleneck's weight (0: no bottleneck).
        task_reward_net: optional head ``(state, belief) -> reward logits`` on the task part, trained
            on the true reward (``loss_model_task_reward``), for world models whose own reward head
            reads the whole latent.

    Also adds ``loss_model_first_prior`` (the first step's dynamics KL, which trains the prior head
    at ``belief = 0``) and the diagnostic ``task_kl`` (nats per step in the task part).
    """

    def __init__(self, world_model, *, prior_net: RSSMPriorV3, task_categoricals: int, task_kl_weight: float,
                 task_reward_net: nn.Module | None = None, **kwargs):
        super().__init__(world_model, **kwargs)
        if not (task_kl_weight >= 0 and task_kl_weight < float("inf")):
            raise ValueError(f"task_kl_weight must be a finite number >= 0, got {task_kl_weight!r}")
        self.__dict__["prior_net"] = prior_net  # owned by the world model
        self.task_categoricals, self.task_kl_weight = task_categoricals, task_kl_weight
        self.task_reward_net = task_reward_net

    def forward(self, tensordict: TensorDict) -> tuple[TensorDict, TensorDict]:
        detach, self.detach_output = self.detach_output, False
        try:
            td_out, out = super().forward(tensordict)
        finally:
            self.detach_output = detach
        c = self.task_categoricals
        posterior = out.get(("next", self.tensor_keys.posterior_logits))[..., :c, :]
        prior = out.get(("next", self.tensor_keys.prior_logits))[..., :c, :]
        first = out.get(FIRST_POSTERIOR_LOGITS)[..., :1, :c, :]
        belief = out.get(("next", keys.BELIEF))
        first_prior = self.prior_net.rnn_to_prior_projector(belief.new_zeros(belief[..., :1, :].shape))
        first_prior = first_prior.view(*first.shape[:-2], -1, first.shape[-1])[..., :c, :]
        _, later = categorical_kl_terms(posterior, prior, free_nats=0.0, unimix=self.unimix)
        first_dynamic, first_rep = categorical_kl_terms(first, first_prior, free_nats=0.0, unimix=self.unimix)
        steps = posterior.shape[-3]
        bottleneck = (later * steps + first_rep) / (steps + 1)
        td_out.set("loss_model_task_bottleneck", (self.task_kl_weight * bottleneck).reshape(1))
        td_out.set("loss_model_first_prior", first_dynamic.reshape(1) * self.lambda_dynamic)
        td_out.set("task_kl", bottleneck.detach().reshape(1))
        if self.task_reward_net is not None:
            logits = self.task_reward_net(out.get(("next", keys.STATE)), out.get(("next", keys.BELIEF)))
            true_reward = out.get(("next", self.tensor_keys.true_reward))
            task_reward = two_hot_cross_entropy(logits, true_reward, self.reward_bins).mean()
            td_out.set("loss_model_task_reward", (self.lambda_reward * task_reward).reshape(1))
        return td_out, out.data if detach else out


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
    task_dims: tuple[int, int] | None = None  # (state, belief) sizes of the task part of a split latent
    encoder: nn.Module | None = None  # observation -> embedding
    posterior_net: RSSMPosteriorV3 | None = None
    prior_net: RSSMPriorV3 | None = None  # (state, belief, action) -> (prior logits, prior state, next belief)
    spec: dict | None = None  # the agent spec it was built from (mist_torchrl.agent.make_agent)

    def task_coordinates(self) -> torch.Tensor | None:
        """Boolean ``[state_dim + belief_dim]``: the task part of a split latent (``None`` without a split)."""
        if self.task_dims is None:
            return None
        s, b = self.task_dims
        return torch.cat([torch.arange(self.state_dim) < s, torch.arange(self.belief_dim) < b])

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


def make_dreamer_v3(
    *,
    obs_key: str,
    obs_shape: tuple[int, ...],
    action_spec: Bounded,
    hidden_dim: int = 64,
    rnn_hidden_dim: int = 64,
    num_categoricals: int = 8,
    num_classes: int = 8,
    obs_embed_dim: int = 64,
    mlp_layers: int = 2,
    recurrent_model: str = "block_gru",
    num_blocks: int = 8,
    unimix: float = 0.01,
    norm_eps: float = 1e-4,
    num_reward_bins: int = 255,
    num_value_bins: int = 255,
    cnn_depth: int = 16,
    cnn_mults: tuple[int, ...] = (1, 2, 3, 4),
    policy_min_std: float = 0.1,
    policy_max_std: float = 1.0,
    imagination_horizon: int = 15,
    gamma: float = 0.985,
    lmbda: float = 0.95,
    free_bits: float = 1.0,
    dynamic_loss_weight: float = 1.0,
    representation_loss_weight: float = 0.1,
    continuation_horizon: float = 333.0,
    entropy_bonus: float = 3e-4,
    use_reinforce: bool = False,
    replay_value_loss_weight: float = 0.3,
    slow_critic_tau: float = 0.02,
    independent_blocks: bool = False,
    task_blocks: int = 0,
    decoder_task_grad: bool = False,
    task_kl_weight: float = 0.0,
    world_model_heads: str = "task",
    structure_loss=None,
    imagination_reward: str = "world_model",
    device: torch.device | str = "cpu",
) -> DreamerV3Parts:
    """Build a DreamerV3 agent from TorchRL modules and losses.

    Args:
        obs_key: observation key read by the encoder (``"observation"`` for
            vectors, ``"pixels"`` for uint8 ``[C, H, W]`` images).
        obs_shape: shape of one observation.
        action_spec: bounded continuous action spec (its last dim is the action size).
        structure_loss: a :class:`~mist_torchrl.structure.MistStructureLoss`. When given,
            the actor and value read only the masked latent (``mist_state``,
            ``mist_belief``), and ``loss`` is a :class:`~mist_torchrl.structure.MistDreamerV3Loss`.
            ``None``: plain DreamerV3.
        imagination_reward: which reward head scores imagined steps when ``structure_loss`` is
            given: ``"world_model"`` (default, the world model's own head) or ``"masked"`` (the
            structure's masked reward head, which reads ``[m (.) s, a]``). On the built-in POMDP
            (seed 0) the masked head lowered the eval return from -29.3 to -40.1 with the mask,
            and from -22.8 to -55.8 without it.
        independent_blocks: factorise the RSSM into ``num_blocks`` independent blocks
            (:func:`~mist_torchrl.world_model.blocks.make_independent_blocks`), so that
            latent coordinates can align with independent factors of the world.
        task_blocks: ``> 0`` splits the latent into a task part (the first ``task_blocks`` of the
            ``num_blocks`` blocks) and a rest (:func:`~mist_torchrl.world_model.blocks.split_dependencies`):
            the task part's transition, prior and posterior read only the task part, the action and
            the observation embedding; the rest reads everything. The world model's reward and
            continuation heads read only the task part, so whatever predicts reward and termination
            has to live there; the observation decoder reads both parts. ``0``: TorchRL's RSSM as is.
        decoder_task_grad: with a split latent, let the reconstruction loss train the task part.
            ``False`` (default): the decoder reads the task part detached, so the task part carries
            only what the reward, continuation and its own dynamics ask of it, and everything else
            the observation shows (distractors) is left to the rest.
        task_kl_weight: with a split latent, the weight of the task part's information bottleneck
            (:class:`SplitModelLoss`); 0: none.
        world_model_heads: with a split latent, what the world model's reward and continuation heads
            read: ``"task"`` (the task part only) or ``"latent"`` (the whole latent, as in DreamerV3;
            imagined rewards come from it), in which case an auxiliary reward head on the task part
            (``loss_model_task_reward``) is what asks the task part to carry the reward.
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
    if world_model_heads not in ("task", "latent"):
        raise ValueError(f"world_model_heads must be 'task' or 'latent', got {world_model_heads!r}")
    if imagination_reward not in ("masked", "world_model"):
        raise ValueError(f"imagination_reward must be 'masked' or 'world_model', got {imagination_reward!r}")
    action_dim = int(action_spec.shape[-1])
    low, high = (bound.reshape(-1, action_dim)[0].to(device) for bound in (action_spec.space.low, action_spec.space.high))
    state_dim = num_categoricals * num_classes
    feat_dim = state_dim + rnn_hidden_dim
    pixels = len(obs_shape) == 3
    mlp = dict(depth=mlp_layers, num_cells=hidden_dim, norm_eps=norm_eps)

    if pixels:
        conv = DreamerV3ImageEncoder(in_channels=obs_shape[0], depth=cnn_depth, mults=tuple(cnn_mults), norm_eps=norm_eps)
        encoder = nn.Sequential(conv, nn.Linear(conv.output_features(tuple(obs_shape)), obs_embed_dim))
        decoder = DreamerV3ImageDecoder(
            feat_dim, image_shape=tuple(obs_shape), depth=cnn_depth, mults=tuple(cnn_mults), norm_eps=norm_eps
        )
    else:
        encoder = VectorEncoder(obs_shape[-1], obs_embed_dim, **mlp)
        decoder = VectorDecoder(feat_dim, obs_shape[-1], **mlp)

    prior_net = RSSMPriorV3(
        action_shape=torch.Size([action_dim]),
        hidden_dim=hidden_dim,
        rnn_hidden_dim=rnn_hidden_dim,
        num_categoricals=num_categoricals,
        num_classes=num_classes,
        action_dim=action_dim,
        unimix=unimix,
        recurrent_model=recurrent_model,
        num_blocks=num_blocks,
        norm_eps=norm_eps,
    )
    posterior_net = RSSMPosteriorV3(
        hidden_dim=hidden_dim,
        num_categoricals=num_categoricals,
        num_classes=num_classes,
        rnn_hidden_dim=rnn_hidden_dim,
        obs_embed_dim=obs_embed_dim,
        unimix=unimix,
        use_rms_norm=True,
        norm_eps=norm_eps,
    )
    if independent_blocks and task_blocks:
        raise ValueError("independent_blocks and task_blocks are two latent structures; choose one")
    if isinstance(task_blocks, bool) or not isinstance(task_blocks, int) or not 0 <= task_blocks < num_blocks:
        raise ValueError(f"task_blocks must be an integer in [0, num_blocks - 1] = [0, {num_blocks - 1}], "
                         f"got {task_blocks!r}")
    if independent_blocks:
        make_independent_blocks(prior_net, posterior_net, num_blocks=num_blocks)
    task_dims = None
    if task_blocks:
        make_block_dependencies(prior_net, posterior_net, reads=split_dependencies(num_blocks, task_blocks))
        task_dims = (state_dim * task_blocks // num_blocks, rnn_hidden_dim * task_blocks // num_blocks)
    blocks = (latent_blocks(state_dim=state_dim, belief_dim=rnn_hidden_dim, num_blocks=num_blocks)
              if independent_blocks or task_blocks else None)
    head_in = sum(task_dims) if task_dims and world_model_heads == "task" else feat_dim
    reward_net = DreamerV3MLP(head_in, num_reward_bins, outscale=0.0, **{**mlp, "depth": 1})
    reward_decoder = SymExpTwoHot(num_reward_bins)
    continuation_net = DreamerV3MLP(head_in, 1, **{**mlp, "depth": 1})
    if task_dims:
        part = dict(state_dim=task_dims[0], belief_dim=task_dims[1])
        if world_model_heads == "task":
            reward_net = LatentPart(reward_net, mode="task", **part)
            continuation_net = LatentPart(continuation_net, mode="task", **part)
        if not decoder_task_grad:
            decoder = LatentPart(decoder, mode="detach_task", **part)

    nxt = lambda k: ("next", k)
    rollout = RSSMRolloutV3(
        TensorDictModule(
            prior_net,
            in_keys=[keys.STATE, keys.BELIEF, keys.ACTION],
            out_keys=[nxt("prior_logits"), nxt(keys.STATE), nxt(keys.BELIEF)],
        ),
        TensorDictModule(
            posterior_net,
            in_keys=[nxt(keys.BELIEF), nxt(keys.ENCODED)],
            out_keys=[nxt("posterior_logits"), nxt(keys.STATE)],
        ),
        reset_key=None,  # slices never cross episodes; FirstObservationPosterior starts them
    )
    world_model = TensorDictSequential(
        FirstObservationPosterior(encoder, posterior_net, obs_key=obs_key, write_logits=task_dims is not None),
        KeyedModule(encoder, in_keys=[nxt(obs_key)], out_keys=[nxt(keys.ENCODED)]),
        rollout,
        KeyedModule(decoder, in_keys=[nxt(keys.STATE), nxt(keys.BELIEF)], out_keys=[nxt("reco_" + obs_key)]),
        KeyedModule(reward_net, in_keys=[nxt(keys.STATE), nxt(keys.BELIEF)], out_keys=[nxt("reward_logits")]),
        KeyedModule(reward_decoder, in_keys=[nxt("reward_logits")], out_keys=[nxt(keys.REWARD)]),
        KeyedModule(continuation_net, in_keys=[nxt(keys.STATE), nxt(keys.BELIEF)], out_keys=[nxt("continue_pred")]),
    )

    structure = structure_loss.structure if structure_loss is not None else None
    if structure is not None:
        from mist_torchrl.structure.networks import MaskedReward, masked_features_module
        from mist_torchrl.structure.mask import MASKED_BELIEF, MASKED_STATE

        if (structure.state_dim, structure.belief_dim, structure.action_dim) != (state_dim, rnn_hidden_dim, action_dim):
            raise ValueError(
                f"structure sizes (state {structure.state_dim}, belief {structure.belief_dim}, action "
                f"{structure.action_dim}) do not match the model ({state_dim}, {rnn_hidden_dim}, {action_dim})"
            )
        head_keys = [MASKED_STATE, MASKED_BELIEF]
        # The actor (hence the collection policy) registers the mask, so weight syncs carry it; the
        # value reads it by reference (its slow target copy must not hold a mask of its own).
        actor_prefix = [masked_features_module(structure, register=True)]
        value_prefix = [masked_features_module(structure, register=False)]
    else:
        head_keys, actor_prefix, value_prefix = [keys.STATE, keys.BELIEF], [], []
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
            distribution_kwargs={"low": low, "high": high},
            return_log_prob=log_prob,
            **({"log_prob_key": "action_log_prob"} if log_prob else {}),
        )

    actor = ProbabilisticTensorDictSequential(*actor_prefix, actor_params, action_sampler(True))
    # The collection policy's actor: the same modules, without the log-probability nothing reads from
    # collected data (the actor loss computes its own from the distribution).
    acting_actor = ProbabilisticTensorDictSequential(*actor_prefix, actor_params, action_sampler(False))
    value = TensorDictSequential(
        *value_prefix,
        KeyedModule(
            DreamerV3MLP(feat_dim, num_value_bins, outscale=0.0, **mlp),
            in_keys=head_keys,
            out_keys=["state_value_logits"],
        ),
        KeyedModule(SymExpTwoHot(num_value_bins), in_keys=["state_value_logits"], out_keys=["state_value"]),
    )

    policy = DreamerCollectionPolicy(encoder=encoder, posterior=posterior_net, actor=acting_actor, prior=prior_net,
                                     obs_key=obs_key)

    imagination = WorldModelWrapper(
        KeyedModule(prior_net, in_keys=[keys.STATE, keys.BELIEF, keys.ACTION], out_keys=["_", keys.STATE, keys.BELIEF]),
        TensorDictSequential(
            KeyedModule(reward_net, in_keys=[keys.STATE, keys.BELIEF], out_keys=["reward_logits"]),
            KeyedModule(reward_decoder, in_keys=["reward_logits"], out_keys=[keys.REWARD]),
        )
        if structure is None or imagination_reward == "world_model"
        else KeyedModule(
            MaskedReward(structure), in_keys=[keys.STATE, keys.BELIEF, keys.ACTION], out_keys=["reward_logits", keys.REWARD]
        ),
    )
    imagination_env = ImaginationEnv(
        imagination, prior_shape=torch.Size([state_dim]), belief_shape=torch.Size([rnn_hidden_dim]), device=device
    )
    imagination_env.observation_spec = Composite(
        {keys.STATE: Unbounded(state_dim), keys.BELIEF: Unbounded(rnn_hidden_dim)}
    )
    imagination_env.state_spec = imagination_env.observation_spec.clone()
    imagination_env.action_spec = Bounded(low, high, (action_dim,))
    imagination_env.reward_spec = Unbounded((1,))
    continuation = TensorDictSequential(
        KeyedModule(continuation_net, in_keys=[keys.STATE, keys.BELIEF], out_keys=["continue_logits"]),
        KeyedModule(nn.Sigmoid(), in_keys=["continue_logits"], out_keys=["continuation"]),
    )

    # Materialise lazy shapes once.
    with torch.no_grad():
        probe = TensorDict({keys.STATE: torch.zeros(1, state_dim), keys.BELIEF: torch.zeros(1, rnn_hidden_dim)}, [1])
        actor(probe.clone())
        value(probe.clone())

    model_loss_kwargs = {}
    model_loss_class = DreamerV3ModelLoss
    if task_dims:
        model_loss_class = SplitModelLoss
        task_reward_net = None
        if world_model_heads == "latent":
            task_reward_net = LatentPart(DreamerV3MLP(sum(task_dims), num_reward_bins, outscale=0.0,
                                                      **{**mlp, "depth": 1}),
                                         state_dim=task_dims[0], belief_dim=task_dims[1], mode="task")
        model_loss_kwargs = dict(prior_net=prior_net, task_categoricals=num_categoricals * task_blocks // num_blocks,
                                 task_kl_weight=task_kl_weight, task_reward_net=task_reward_net)
    model_loss = model_loss_class(
        world_model,
        **model_loss_kwargs,
        num_reward_bins=num_reward_bins,
        free_bits=free_bits,
        kl_mode="separate",
        lambda_dynamic=dynamic_loss_weight,
        lambda_representation=representation_loss_weight,
        unimix=unimix,
        lambda_continue=1.0,
        continue_target_scale=1.0 - 1.0 / continuation_horizon,
        reco_symlog=not pixels,
        detach_output=replay_value_loss_weight == 0,
    )
    model_loss.set_keys(pixels=obs_key, reco_pixels="reco_" + obs_key)
    actor_loss = DreamerV3ActorLoss(
        actor,
        value,
        imagination_env,
        continuation_model=continuation,
        imagination_horizon=imagination_horizon,
        entropy_bonus=entropy_bonus,
        use_reinforce=use_reinforce,
    )
    actor_loss.make_value_estimator(ValueEstimators.TDLambda, gamma=gamma, lmbda=lmbda)
    value_loss = DreamerV3ValueLoss(
        value, value_loss="two_hot", num_value_bins=num_value_bins, actor_loss=actor_loss, slow_critic_regularization=1.0
    )
    loss_kwargs = dict(replay_value_loss_weight=replay_value_loss_weight, continuation_horizon=continuation_horizon,
                       lmbda=lmbda)
    if structure_loss is None:
        loss = DreamerV3Loss(model_loss, actor_loss, value_loss, **loss_kwargs)
    else:
        from mist_torchrl.structure.loss import MistDreamerV3Loss

        loss = MistDreamerV3Loss(model_loss, actor_loss, value_loss, structure_loss, **loss_kwargs)
    loss = loss.to(device)
    target_updater = SoftUpdate(value_loss, tau=slow_critic_tau)
    return DreamerV3Parts(
        world_model=world_model,
        policy=policy.to(device),
        actor=actor,
        value=value,
        imagination_env=imagination_env,
        loss=loss,
        target_updater=target_updater,
        state_dim=state_dim,
        belief_dim=rnn_hidden_dim,
        obs_key=obs_key,
        structure=structure,
        latent_blocks=blocks,
        task_dims=task_dims,
        encoder=encoder,
        posterior_net=posterior_net,
        prior_net=prior_net,
    )
