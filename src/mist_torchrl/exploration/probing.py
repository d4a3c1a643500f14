"""The probing table (paper Appendix "Full Results on Representation Probing", ``tab:representation``):
collect an exploration dataset per method at one env-step budget, train the same world model on each for
the same number of updates, and probe its posterior for every ground-truth factor.

Methods (``METHODS``):

* ``random``: uniform random actions.
* ``diayn`` / ``metra``: a skill-conditioned policy ``pi(a | o, z)`` trained with TorchRL's ``SACLoss`` on
  the method's intrinsic reward (:class:`~mist_torchrl.exploration.DIAYNRewardTransform`,
  :class:`~mist_torchrl.exploration.METRARewardTransform`, relabelled with the current networks at
  every update); every env step it takes is in the dataset.
* ``plan2explore``: a policy ``pi(a | o)`` trained with TorchRL's ``SACLoss`` (the same code as the skill
  libraries, :class:`DisagreementExplorer`) on the disagreement of an ensemble of one-step heads
  ``[o_t, a_t] -> o_{t+1}`` (:class:`~mist_torchrl.exploration.ensemble.EnsembleMLP`, fitted on the same
  batches); every env step it takes is in the dataset.
* ``curious_replay``: random actions as ``random``; the world model trains from TorchRL's prioritised
  sequence sampler with each sampled sequence's model loss as its priority
  (:class:`~mist_torchrl.exploration.curious_replay.CuriousReplayAdapter`).
* ``mist``: the METRA (or DIAYN) library trained on the first ``1 - probing_fraction`` of the budget (the
  very data of that method's first part), then the probing phase (paper: 10% of the env steps): candidate
  skills are rolled out from interventions (``reset_with``: one factor set to ``V`` values, two rollouts
  per value), a :class:`~mist_torchrl.exploration.SegmentEncoder` is trained on Eq. 5 over those segments,
  each candidate is scored by its mean ``L_cl`` over the factors (lower = more informative), and the rest
  of the phase is collected with the best ``keep`` skills. The scoring rollouts are env steps too: they
  count against the budget and are stored in the dataset.

What the networks read: the raw observation (concatenated with the skill for the policy), or with
``latent=`` (:class:`~mist_torchrl.exploration.latent.LatentWorldModel`) the posterior ``[s, h]`` of a world model of
the explorer's own, trained on the explorer's batches and never by a skill loss (paper Appendix C). Departures still
to close (issue 11): the separability loss
updates the skill policy only when asked (``SkillLibrary(separability_weight > 0)``: paired intervention rounds
whose Eq. 5 score joins the skill reward); Plan2Explore's ensemble reads the raw observation and predicts the
next one unless it gets ``latent=`` too.

Probing: fresh rollouts under uniform random actions from random factor configurations (the env's own
reset draw, or every factor uniform on ``[-1, 1]``: the probing scaffolds ``probe_mass`` / ``probe_switch``
start their gate factor away from where the hidden factor shows, so only the second probes it), the trained world model's posterior over each whole rollout (``[posterior class
probabilities, belief]``, as :func:`~mist_torchrl.report.structure_report`), and
:func:`~mist_torchrl.probes.probe_r2` (two-layer MLP, 128 hidden, 40% of the episodes fitted, 60% held out).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import CatTensors, Compose, EnvBase, ObservationNorm, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss, SoftUpdate

from mist_torchrl import keys
from mist_torchrl.adaptation import WorldModelAdapter
from mist_torchrl.exploration._checks import check_choice, check_int
from mist_torchrl.exploration.curious_replay import CuriousReplayAdapter
from mist_torchrl.exploration.diayn import DIAYNLoss, DIAYNRewardTransform, SkillDiscriminator
from mist_torchrl.exploration.ensemble import DisagreementRewardTransform, EnsembleLoss, EnsembleMLP
from mist_torchrl.exploration.latent import LATENT, LatentWorldModel
from mist_torchrl.exploration.metra import METRALoss, METRARewardTransform
from mist_torchrl.exploration.separability import (
    SEGMENTS,
    SEPARABILITY_REWARD,
    SegmentEncoder,
    SegmentSeparabilityLoss,
    SeparabilityRewardTransform,
)
from mist_torchrl.exploration.skills import INTRINSIC_REWARD, SKILL, SkillTransform, sample_skills
from mist_torchrl.policies import mlp_actor, mlp_qvalue
from mist_torchrl.probes import probe_r2
from mist_torchrl.replay import TRAJ_KEY, replay_keys

__all__ = [
    "METHODS",
    "PROBE_INITS",
    "SEGMENT_AT",
    "SKILL_INPUT",
    "SKILL_LIBRARIES",
    "DisagreementExplorer",
    "ExplorationData",
    "SkillLibrary",
    "SkillSetTransform",
    "choose_factors",
    "collect",
    "controllable_factors",
    "coverage",
    "explore",
    "intervention_segments",
    "library_phase",
    "mist_phase_frames",
    "mist_probing",
    "observation_standardizer",
    "paired_intervention_reset",
    "paired_reset",
    "posterior_features",
    "prior_skills",
    "probe_world_model",
    "revealed_fraction",
    "rollout_policy",
    "score_skills",
    "separability_lengths",
    "separability_library_phase",
    "paired_segments",
    "reveal_horizon",
    "scoring_frames",
    "SCORINGS",
    "SCORING_ENCODERS",
    "SCORING_SPLITS",
    "heldout_envs_ok",
    "resolve_scoring_split",
    "train_world_model",
    "uniform_factor_reset",
]

METHODS = ("random", "diayn", "metra", "mist", "plan2explore", "curious_replay")
"""Methods of the probing table."""
SKILL_LIBRARIES = ("diayn", "metra")
SKILL_INPUT = "skill_input"
"""``[observation, skill]``: what the skill policy and its Q-functions read."""


def controllable_factors(spec) -> tuple[str, ...]:
    """Factors an action reaches, directly or through other factors (a ``FactoredSpec``), in factor order."""
    reached = {f.name for f in spec.factors if f.action_parents}
    grew = True
    while grew:
        grew = False
        for f in spec.factors:
            if f.name not in reached and set(f.factor_parents) & reached:
                reached.add(f.name)
                grew = True
    return tuple(n for n in spec.factor_names if n in reached)


class SkillSetTransform(SkillTransform):
    """A :class:`~mist_torchrl.exploration.SkillTransform` whose draws come from a fixed set of skills
    (uniformly, by index) instead of the whole sphere: the selected probing skills, or one skill.

    Args:
        skills: ``[K, d_z]`` unit vectors.

    Keyword Args:
        every, skill_key, steps_key, generator: as :class:`~mist_torchrl.exploration.SkillTransform`.
    """

    def __init__(self, skills: torch.Tensor, **kwargs):
        if skills.ndim != 2 or skills.shape[0] < 1:
            raise ValueError(f"skills must be [K, d_z] with K >= 1, got {tuple(skills.shape)}")
        super().__init__(dim=int(skills.shape[-1]), **kwargs)
        self.register_buffer("skills", skills.detach().float().clone())

    def _draw(self, batch: torch.Size, device) -> torch.Tensor:
        k = self.skills.shape[0]
        g = self.generator
        index = torch.randint(k, tuple(batch), generator=g, device=g.device if g is not None else "cpu")
        return self.skills.to(index.device)[index].to(device)


class ExplorationData:
    """The collected batches ``[num_envs, time]`` of one method, with trajectory ids kept distinct across
    sources (each collector numbers its trajectories from 0)."""

    def __init__(self, batches: Sequence[TensorDictBase] = (), next_traj: int = 0):
        self.batches, self.next_traj = list(batches), int(next_traj)
        self._base = self.next_traj

    def copy(self) -> ExplorationData:
        return ExplorationData(self.batches, self.next_traj)

    def new_source(self) -> None:
        """The next batches come from a new collector (or rollouts): number them after every stored one."""
        self._base = self.next_traj

    def number(self, batch: TensorDictBase) -> TensorDictBase:
        """Renumber ``batch``'s trajectory ids (in place) after every stored one of an earlier source."""
        ids = batch.get(TRAJ_KEY) + self._base
        batch.set(TRAJ_KEY, ids)
        self.next_traj = max(self.next_traj, int(ids.max()) + 1)
        return batch

    def extend(self, batch: TensorDictBase, *, numbered: bool = False) -> None:
        """Store ``batch`` (renumbered first unless ``numbered``: :meth:`number` already ran on it)."""
        self.batches.append(batch if numbered else self.number(batch))

    @property
    def frames(self) -> int:
        return sum(b.numel() for b in self.batches)


def collect(env: EnvBase, policy, frames: int, *, frames_per_batch: int, data: ExplorationData,
            on_batch: Callable[[TensorDictBase], None] | None = None, keep: Sequence | None = None,
            init_random_frames: int = 0, progress=None) -> None:
    """Run a TorchRL ``Collector`` for ``frames`` env steps (``policy=None``: uniform random actions), store
    every batch in ``data`` (only the ``keep`` keys) and call ``on_batch(batch)`` after each."""
    if frames <= 0:
        return
    data.new_source()
    whole = frames // frames_per_batch * frames_per_batch
    # A collector only takes whole batches: the rest of the budget is one shorter batch of a second one.
    for total, per_batch in ((whole, frames_per_batch), (frames - whole, frames - whole)):
        if total == 0:
            continue
        collector = Collector(env, policy, frames_per_batch=per_batch, total_frames=total,
                              init_random_frames=init_random_frames, env_device="cpu", storing_device="cpu",
                              exploration_type=ExplorationType.RANDOM)
        try:
            for batch in collector:
                data.number(batch)  # before on_batch: a latent explorer's world model needs distinct ids
                if on_batch is not None:
                    on_batch(batch)
                    collector.update_policy_weights_()
                data.extend(batch.select(*keep) if keep is not None else batch, numbered=True)
                if progress is not None:
                    progress.update(batch.numel())
        finally:
            collector.shutdown()
        data.new_source()


class SkillLibrary(nn.Module):
    """A skill library: ``pi(a | o, z)`` trained by TorchRL's ``SACLoss`` on DIAYN's or METRA's intrinsic
    reward, and the network that reward reads (discriminator ``q(z | o)`` or ``phi``), trained by
    :class:`~mist_torchrl.exploration.DIAYNLoss` / :class:`~mist_torchrl.exploration.METRALoss` on the same
    batches. The reward transform holds that network (the RND pattern) and relabels every SAC batch.

    Args:
        method: ``"diayn"`` or ``"metra"``.
        obs_dim: observation features (what the networks read without ``latent``; the segment encoder's input).
        action_spec: the env's bounded action spec.

    Keyword Args:
        skill_dim, every: the skill prior's ``d_z`` and the steps a skill is held.
        num_cells, depth: actor / Q-function / skill-network MLP sizes.
        lr, gamma, tau, alpha_init: SAC (Adam for every part).
        batch_size, buffer_size, utd_ratio: transitions per update, kept transitions, updates per env step.
        device: where the networks train.
        separability_weight: weight ``w`` of segment separability in the SAC reward (0, default: off): SAC then
            trains on ``r_skill + w * r_sep``, with ``r_sep`` the per-step
            :class:`~mist_torchrl.exploration.SeparabilityRewardTransform` reward of paired intervention rollouts
            (:meth:`train_separability`; 0 on the other transitions), computed by the encoder that
            :class:`~mist_torchrl.exploration.SegmentSeparabilityLoss` trains on the same rollouts.
        segment_length, encoder_dim, encoder_hidden, encoder_lr, encoder_updates: that segment encoder (``k``
            transitions per segment, its sizes, Adam step size, updates per set of rollouts).
        segment_window: cut the separability segments from the last ``segment_window`` steps of each paired
            rollout only (``None``, default: the whole rollout); see
            :class:`~mist_torchrl.exploration.SeparabilityRewardTransform` and :func:`separability_lengths`.
        latent: a :class:`~mist_torchrl.exploration.latent.LatentWorldModel`: the policy, Q-functions and skill
            network read its world model's latent (``"wm_latent"``) instead of ``"observation"``, and that world
            model trains on every batch :meth:`train_on` gets (the segment encoder keeps reading observation
            segments, as the paper's Eq. 5). ``None`` (default): the raw observation.
    """

    def __init__(self, method: str, obs_dim: int, action_spec, *, skill_dim: int = 8, every: int | None = 50,
                 num_cells: int = 256, depth: int = 2, lr: float = 3e-4, gamma: float = 0.99, tau: float = 0.005,
                 alpha_init: float = 0.1, batch_size: int = 256, buffer_size: int = 100_000, utd_ratio: float = 0.25,
                 device: torch.device | str = "cpu", separability_weight: float = 0.0, segment_length: int = 8,
                 encoder_dim: int = 32, encoder_hidden: int = 256, encoder_lr: float = 1e-3,
                 encoder_updates: int = 50, segment_window: int | None = None, latent: LatentWorldModel | None = None):
        super().__init__()
        if not (isinstance(separability_weight, (int, float)) and separability_weight >= 0):
            raise ValueError(f"separability_weight must be a number >= 0, got {separability_weight!r}")
        self.separability_weight = float(separability_weight)
        self.method = check_choice("method", method, SKILL_LIBRARIES)
        in_dim = self._set_input(obs_dim, latent)
        self.skill_dim, self.every = check_int("skill_dim", skill_dim, 2), every
        self.utd_ratio, self.device = float(utd_ratio), torch.device(device)
        if method == "diayn":
            self.network = SkillDiscriminator(in_dim, skill_dim, hidden=num_cells, depth=depth).to(device)
            self.skill_loss = DIAYNLoss(self.network)
            self.skill_loss.set_keys(observation=("next", self.obs_key))
            self._reward_class = DIAYNRewardTransform
            self._metric = "accuracy"
        else:
            self.network = nn.Sequential(nn.Linear(in_dim, num_cells), nn.ReLU(), nn.Linear(num_cells, num_cells),
                                         nn.ReLU(), nn.Linear(num_cells, skill_dim)).to(device)
            self.skill_loss = METRALoss(self.network)
            self.skill_loss.set_keys(observation=self.obs_key, next_observation=("next", self.obs_key))
            self._reward_class = METRARewardTransform
            self._metric = "phi_spread"
        self._init_sac(SKILL_INPUT, in_dim + skill_dim, action_spec, num_cells=num_cells, depth=depth, lr=lr,
                       gamma=gamma, tau=tau, alpha_init=alpha_init, batch_size=batch_size, buffer_size=buffer_size)
        if self.separability_weight > 0:
            self.encoder = SegmentEncoder(obs_dim, check_int("segment_length", segment_length) + 1, encoder_dim,
                                          hidden=encoder_hidden).to(device)
            self.separability_loss = SegmentSeparabilityLoss(self.encoder)
            self.separability_reward = SeparabilityRewardTransform(  # the same encoder
                self.encoder, segment_length, window=segment_window)
            self.encoder_optimizer = torch.optim.Adam(self.encoder.parameters(), lr=encoder_lr)
            self.encoder_updates = check_int("encoder_updates", encoder_updates)
            self.segment_buffer = ReplayBuffer(storage=LazyTensorStorage(4096, device=device), batch_size=256)
            self.history.update(separability_loss=[], separability_accuracy=[], separability_reward=[])

    def _set_input(self, obs_dim: int, latent) -> int:
        """What the networks read: ``self.obs_key`` and its features (``latent``'s, else ``obs_dim``)."""
        check_int("obs_dim", obs_dim)
        if latent is not None and not isinstance(latent, LatentWorldModel):
            raise TypeError(f"latent must be a LatentWorldModel or None, got {type(latent).__name__}")
        self.latent = latent
        self.obs_key = keys.OBSERVATION if latent is None else LATENT
        return obs_dim if latent is None else latent.dim

    def _input_transforms(self) -> list:
        """The transforms before the skill's: the world model's latent, when the networks read it."""
        return [] if self.latent is None else [self.latent.make_transform()]

    def _init_sac(self, in_key, in_dim: int, action_spec, *, num_cells: int, depth: int, lr: float, gamma: float,
                  tau: float, alpha_init: float, batch_size: int, buffer_size: int) -> None:
        """The SAC part (actor over ``in_key``, two Q-functions, Adam over SAC + ``skill_loss``, the buffer);
        ``network``, ``skill_loss`` and ``_reward_class`` must exist."""
        device = self.device
        net = {"in_key": in_key, "in_dim": in_dim, "num_cells": num_cells, "depth": depth, "device": device}
        self.actor = mlp_actor(action_spec=action_spec, **net)
        qvalue = mlp_qvalue(action_dim=int(action_spec.shape[-1]), **net)
        self.sac = SACLoss(self.actor, qvalue, num_qvalue_nets=2, loss_function="l2", alpha_init=alpha_init,
                           delay_qvalue=True)
        self.sac.set_keys(reward=INTRINSIC_REWARD)
        self.sac.make_value_estimator(gamma=gamma)
        self.target = SoftUpdate(self.sac, tau=tau)
        self.optimizer = torch.optim.Adam(list(self.sac.parameters()) + list(self.skill_loss.parameters()), lr=lr)
        self.reward = self._reward_class(self.network, observation_key=self.obs_key)  # relabels replayed batches
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(buffer_size, device=device), batch_size=batch_size)
        self.batch_size, self._owed, self.updates = batch_size, 0.0, 0
        self.history: dict[str, list[float]] = {"intrinsic_reward": [], "skill_metric": []}

    def skill_transform(self, skills: torch.Tensor | None = None, generator=None) -> SkillTransform:
        """The prior's :class:`SkillTransform` (``skills=None``) or a :class:`SkillSetTransform` over ``skills``."""
        if skills is None:
            return SkillTransform(dim=self.skill_dim, every=self.every, generator=generator)
        return SkillSetTransform(skills, every=self.every, generator=generator)

    def make_env(self, env: EnvBase, skills: torch.Tensor | None = None, generator=None) -> TransformedEnv:
        """``env`` with a skill (from the prior or from ``skills``), the intrinsic reward and ``skill_input``."""
        return TransformedEnv(env, Compose(
            *self._input_transforms(), self.skill_transform(skills, generator),
            self._reward_class(self.network, observation_key=self.obs_key),  # a transform has one env
            CatTensors(in_keys=[self.obs_key, SKILL], out_key=SKILL_INPUT, del_keys=False)), auto_unwrap=False)

    def relabel(self, batch: TensorDictBase) -> TensorDictBase:
        """The current networks' skill reward; with ``separability_weight`` plus ``w`` times the stored
        separability reward (computed when the rollouts were collected, as RND's reward is)."""
        batch = self.reward(batch)
        if self.separability_weight > 0:
            reward = batch.get(("next", INTRINSIC_REWARD)) + self.separability_weight * batch.get(
                ("next", SEPARABILITY_REWARD))
            batch.set(("next", INTRINSIC_REWARD), reward)
        return batch

    _STORED = (SKILL, SKILL_INPUT, keys.ACTION, ("next", SKILL), ("next", SKILL_INPUT), ("next", INTRINSIC_REWARD),
               ("next", SEPARABILITY_REWARD), ("next", "done"), ("next", "terminated"))

    def train_separability(self, rollouts: TensorDictBase) -> dict[str, float]:
        """One set of paired intervention rollouts ``[2V, T]`` under one skill (rows ``j`` and ``V + j`` at the
        same values): ``encoder_updates`` steps of :class:`~mist_torchrl.exploration.SegmentSeparabilityLoss`
        on their segments (and earlier sets'), then their separability reward with the updated encoder, then
        :meth:`train_on` them (the SAC buffer and updates)."""
        if self.separability_weight <= 0:
            raise RuntimeError("train_separability needs separability_weight > 0")
        self.segment_buffer.extend(self.separability_reward.segments(rollouts).reshape(-1).to(self.device))
        out = None
        for _ in range(self.encoder_updates):
            out = self.separability_loss(self.segment_buffer.sample())
            self.encoder_optimizer.zero_grad(set_to_none=True)
            out["loss_separability"].backward()
            self.encoder_optimizer.step()
        rollouts = self.separability_reward(rollouts)
        stats = {"separability_loss": out["loss_separability"].item(),
                 "separability_accuracy": out["separability_accuracy"].item(),
                 "separability_reward": rollouts.get(("next", SEPARABILITY_REWARD)).sum(1).mean().item()}
        for key, value in stats.items():
            self.history[key].append(value)
        self.train_on(rollouts)
        return stats

    def train_on(self, batch: TensorDictBase) -> dict[str, float]:
        """Store a collector batch and take ``utd_ratio`` updates per env step in it (SAC + skill loss); with
        ``latent``, its world model first takes its own updates on the batch (which must carry trajectory ids
        distinct from earlier batches', as :func:`collect` and :class:`ExplorationData` number them)."""
        if self.latent is not None:
            self.latent.train_on(batch)
        self.history["intrinsic_reward"].append(batch.get(("next", INTRINSIC_REWARD)).float().mean().item())
        if self.separability_weight > 0:  # the SAC buffer holds both sources: one key set, r_sep = 0 if not scored
            if ("next", SEPARABILITY_REWARD) not in batch.keys(True):
                batch.set(("next", SEPARABILITY_REWARD), torch.zeros_like(batch.get(("next", INTRINSIC_REWARD))))
            batch = batch.select(*self._STORED, self.obs_key, ("next", self.obs_key))
        self.buffer.extend(batch.reshape(-1).to(self.device))
        if len(self.buffer) < self.batch_size:
            return {}
        self._owed += batch.numel() * self.utd_ratio
        metrics = {}
        for _ in range(int(self._owed)):
            sample = self.relabel(self.buffer.sample())
            sac, skill = self.sac(sample), self.skill_loss(sample)
            total = sac["loss_actor"] + sac["loss_qvalue"] + sac["loss_alpha"] + sum(
                v for k, v in skill.items() if k.startswith("loss_"))
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.optimizer.step()
            self.target.step()
            self.updates += 1
            metrics = {self._metric: skill[self._metric].item()}
        self._owed -= int(self._owed)
        if metrics:
            self.history["skill_metric"].append(next(iter(metrics.values())))
        return metrics

    @torch.no_grad()
    def stats(self, batch: TensorDictBase) -> dict[str, float]:
        """DIAYN nearest-of-K accuracy (chance ``1/K``) or METRA phi spread on a batch of skill rollouts."""
        out = self.skill_loss(batch.reshape(-1).to(self.device))
        if self.method == "diayn":
            return {"diayn_accuracy": out["accuracy"].item(), "diayn_chance": 1.0 / self.skill_loss.num_candidates}
        return {"metra_phi_spread": out["phi_spread"].item()}


class DisagreementExplorer(SkillLibrary):
    """Plan2Explore's exploration policy: :class:`SkillLibrary`'s SAC (the same code, no skill) on the
    disagreement of an :class:`~mist_torchrl.exploration.ensemble.EnsembleMLP` of one-step heads
    ``[o_t, a_t] -> o_{t+1}``, which :class:`~mist_torchrl.exploration.ensemble.EnsembleLoss` fits on the same
    batches (members differ by their independent initialisation). The actor and Q-functions read
    ``"observation"`` (with ``latent``: the world model's latent, and the heads predict the next latent,
    ``[s_t, a_t] -> s_{t+1}`` as the paper's Plan2Explore).

    Args:
        obs_dim: observation features. action_spec: the env's bounded action spec.

    Keyword Args:
        members, ensemble_hidden, ensemble_depth: the ensemble (``K``, width, hidden layers).
        Others: as :class:`SkillLibrary`.
    """

    def __init__(self, obs_dim: int, action_spec, *, members: int = 5, ensemble_hidden: int = 256,
                 ensemble_depth: int = 2, num_cells: int = 256, depth: int = 2, lr: float = 3e-4,
                 gamma: float = 0.99, tau: float = 0.005, alpha_init: float = 0.1, batch_size: int = 256,
                 buffer_size: int = 100_000, utd_ratio: float = 0.25, device: torch.device | str = "cpu",
                 latent: LatentWorldModel | None = None):
        nn.Module.__init__(self)
        self.method, self.skill_dim, self.every = "plan2explore", None, None
        self.separability_weight = 0.0
        self.utd_ratio, self.device = float(utd_ratio), torch.device(device)
        in_dim = self._set_input(obs_dim, latent)
        action_dim = int(action_spec.shape[-1])
        self.network = EnsembleMLP(in_dim=in_dim + action_dim, out_dim=in_dim, members=members,
                                   hidden=ensemble_hidden, depth=ensemble_depth).to(device)
        self.skill_loss = EnsembleLoss(self.network, in_keys=(self.obs_key, keys.ACTION),
                                       target_key=("next", self.obs_key))
        self._reward_class, self._metric = DisagreementRewardTransform, "disagreement"
        self._init_sac(self.obs_key, in_dim, action_spec, num_cells=num_cells, depth=depth, lr=lr, gamma=gamma,
                       tau=tau, alpha_init=alpha_init, batch_size=batch_size, buffer_size=buffer_size)

    def skill_transform(self, skills=None, generator=None):
        raise TypeError("plan2explore has no skills")

    def make_env(self, env: EnvBase, skills: torch.Tensor | None = None, generator=None) -> TransformedEnv:
        """``env`` with the disagreement reward (``skills`` must be ``None``)."""
        if skills is not None:
            raise TypeError("plan2explore has no skills")
        return TransformedEnv(env, Compose(*self._input_transforms(), DisagreementRewardTransform(
            self.network, observation_key=self.obs_key)), auto_unwrap=False)

    @torch.no_grad()
    def stats(self, batch: TensorDictBase) -> dict[str, float]:
        """The ensemble's disagreement and mean one-step error on a batch of the policy's rollouts."""
        out = self.skill_loss(batch.reshape(-1).to(self.device))
        return {"plan2explore_disagreement": out["disagreement"].item(),
                "plan2explore_ensemble_mse": out["ensemble_mse"].item()}


def rollout_policy(env: EnvBase, policy, steps: int, reset: TensorDictBase | None = None) -> TensorDictBase:
    """``steps`` steps of ``policy`` (``None``: uniform random actions) in ``env`` from a reset; ``reset``: a reset
    tensordict whose ``("intervention", ...)`` entries (if any) reach the factored POMDP under any transforms
    (passed as its ``intervention=`` reset keyword, which ``TransformedEnv`` forwards; inside the tensordict
    ``TransformedEnv`` would drop them)."""
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        if reset is None:
            return env.rollout(steps, policy, break_when_any_done=False)
        intervention = reset.get(keys.INTERVENTION, None)
        start = env.reset(reset) if intervention is None else env.reset(reset.exclude(keys.INTERVENTION),
                                                                          intervention=intervention)
        return env.rollout(steps, policy, tensordict=start, auto_reset=False, break_when_any_done=False)


def _with_traj_ids(rollout: TensorDictBase) -> TensorDictBase:
    rows = torch.arange(rollout.shape[0]).unsqueeze(-1).expand(rollout.shape[:2])
    rollout.set(TRAJ_KEY, rows.clone())
    return rollout


def _store(data: ExplorationData | None, rollout: TensorDictBase, keep: Sequence | None, progress) -> None:
    """Append ``rollout`` to ``data`` (each row one trajectory, numbered after every earlier one) and count its
    steps on ``progress``; either may be ``None``."""
    if data is not None:
        data.new_source()
        rollout = data.number(_with_traj_ids(rollout))  # in place: the caller may train on it next
        data.extend(rollout.select(*keep) if keep is not None else rollout, numbered=True)
    if progress is not None:
        progress.update(rollout.numel())


def intervention_segments(env: EnvBase, policy, skill_env: Callable[[torch.Tensor], EnvBase], skills: torch.Tensor,
                          factors: Sequence[str], *, factor_names: Sequence[str], ranges: dict,
                          length: int, segment_length: int, segment_at: str = "start",
                          data: ExplorationData | None = None, keep: Sequence | None = None,
                          progress=None) -> TensorDict:
    """Eq. 5's segment sets for every (skill, factor): ``[C, F, 2V]`` anchors with their positives and
    negatives, under ``("segments", ...)``.

    For skill ``z`` and factor ``n``, the ``N = 2V`` envs of ``env`` reset with factor ``n`` at ``V`` evenly
    spaced values of its range (twice each: rows ``j`` and ``V + j``), the other factors drawn as usual, and
    roll ``length`` steps under ``z``. The segment is ``o_{t:t+k}`` (``k + 1`` observations), from the
    rollout's start (``segment_at="start"``, ``t = 0``) or its end (``"end"``, ``t = length - k``: what a skill
    shows only after it has acted for a while, such as a mass once the cube is lifted). Each row is an
    anchor; its positive is the other rollout at the same value, its negatives the other rollout's segments
    at the ``V - 1`` other values. The rollouts are appended to ``data`` (each row one trajectory).
    """
    n = env.batch_size[0]
    check_choice("segment_at", segment_at, SEGMENT_AT)
    if n < 4 or n % 2:
        raise ValueError(f"intervention segments need an even number of envs >= 4, got {n}")
    v = n // 2
    other = torch.tensor([[j for j in range(v) if j != i] for i in range(v)])  # [V, V-1]
    anchors, positives, negatives = [], [], []
    for z in skills:
        tenv = skill_env(z.unsqueeze(0))
        per_factor = ([], [], [])
        for name in factors:
            low, high = ranges[name]
            values = low + (high - low) * (torch.arange(v, dtype=torch.float32) + 0.5) / v
            column = torch.zeros(n, len(factor_names))
            column[:, list(factor_names).index(name)] = values.repeat(2)
            mask = torch.zeros(n, len(factor_names), dtype=torch.bool)
            mask[:, list(factor_names).index(name)] = True
            reset = TensorDict({(keys.INTERVENTION, "values"): column, (keys.INTERVENTION, "mask"): mask}, [n])
            roll = rollout_policy(tenv, policy, length, reset)
            obs = torch.cat([roll[keys.OBSERVATION][:, :1], roll["next", keys.OBSERVATION]], 1)
            obs = obs[:, :segment_length + 1] if segment_at == "start" else obs[:, -(segment_length + 1):]
            first, second = obs[:v], obs[v:]
            per_factor[0].append(torch.cat([first, second]))
            per_factor[1].append(torch.cat([second, first]))
            per_factor[2].append(torch.cat([second[other], first[other]]))
            _store(data, roll, keep, progress)
        for out, part in zip((anchors, positives, negatives), per_factor):
            out.append(torch.stack(part))
    c, f = len(skills), len(factors)
    return TensorDict({(SEGMENTS, "anchor"): torch.stack(anchors), (SEGMENTS, "positive"): torch.stack(positives),
                       (SEGMENTS, "negatives"): torch.stack(negatives)}, [c, f, n])


SCORING_SPLITS = ("heldout", "in_sample")
"""Which segments score the candidates once the encoder has trained: ``heldout``, rollouts it did not train on
(two sets of paired rollouts at the same factor values, each fitted on and the other scored), or ``in_sample``, the
very segments it trained on (an encoder that memorises its few segments can score every candidate near Eq. 5's
floor, whatever the segments show of the factor)."""


def _fit_encoder(loss: SegmentSeparabilityLoss, optimizer: torch.optim.Optimizer, segments: TensorDict,
                 updates: int) -> TensorDictBase | None:
    flat, out = segments.reshape(-1), None
    for _ in range(updates):
        out = loss(flat)
        optimizer.zero_grad(set_to_none=True)
        out["loss_separability"].backward()
        optimizer.step()
    return out


def score_skills(segments: TensorDict, *, encoder_dim: int = 32, hidden: int = 256, updates: int = 200,
                 lr: float = 1e-3, seed: int = 0, encoder: nn.Module | None = None,
                 optimizer: torch.optim.Optimizer | None = None,
                 split: str = "in_sample") -> tuple[torch.Tensor, dict[str, float]]:
    """Train a :class:`SegmentEncoder` on every segment set (Eq. 5, ``tau = 1``), then score each skill by its
    mean per-anchor ``L_cl`` over the other dimensions (factors or segment windows, and anchors): ``[C]``,
    lower = more informative. ``encoder`` (with its ``optimizer``): fine-tune that encoder (e.g. the one a
    :class:`SkillLibrary` trained on its separability rounds) instead of a fresh one.

    ``split`` (:data:`SCORING_SPLITS`): ``"in_sample"`` scores the segments the encoder trained on. ``"heldout"``
    takes ``segments`` as ``[C, 2, ...]``: two sets of rollouts at the same factor values (as
    :func:`paired_segments` makes them with ``heldout=True``); an encoder trains on one set and scores the other,
    both ways, and each candidate's score is the mean of the two. Each held-out encoder starts from a copy of
    ``encoder`` with a fresh Adam of ``lr`` (``encoder`` itself is left as it was), or from the same fresh one."""
    check_choice("split", split, SCORING_SPLITS)
    if split == "heldout" and (segments.ndim < 3 or segments.shape[1] != 2):
        raise ValueError(f"split='heldout' takes segments [C, 2, ..., 2V] (two rollout sets at the same values), "
                         f"got batch size {tuple(segments.shape)}")
    anchor = segments.get((SEGMENTS, "anchor"))
    k, d = anchor.shape[-2:]

    def fresh() -> nn.Module:
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            return SegmentEncoder(d, k, encoder_dim, hidden=hidden)

    if split == "in_sample":
        encoder = fresh() if encoder is None else encoder
        segments = segments.to(next(encoder.parameters()).device)
        loss = SegmentSeparabilityLoss(encoder)
        out = _fit_encoder(loss, optimizer or torch.optim.Adam(encoder.parameters(), lr=lr), segments, updates)
        scores = loss.scores(segments).mean((-1, -2))  # [C]
        accuracy = float(out["separability_accuracy"]) if out is not None else float("nan")
    else:
        scores, accuracies = 0.0, []
        for fit, held in ((0, 1), (1, 0)):
            fold_encoder = fresh() if encoder is None else copy.deepcopy(encoder)
            device = next(fold_encoder.parameters()).device
            loss = SegmentSeparabilityLoss(fold_encoder)
            _fit_encoder(loss, torch.optim.Adam(fold_encoder.parameters(), lr=lr), segments[:, fit].to(device),
                         updates)
            held_out = segments[:, held].to(device)
            scores = scores + loss.scores(held_out).mean((-1, -2)) / 2
            with torch.no_grad():
                accuracies.append(float(loss(held_out.reshape(-1))["separability_accuracy"]))
        accuracy = sum(accuracies) / 2
    stats = {"separability_loss": float(scores.mean()), "separability_accuracy": accuracy,
             "infonce_identical": math.log(1 + segments.get((SEGMENTS, "negatives")).shape[-3])}
    return scores.cpu(), stats


def paired_segments(env: EnvBase, policy, skill_env: Callable[[torch.Tensor], EnvBase], skills: torch.Tensor,
                    factors: Sequence[str], *, length: int,
                    transform: SeparabilityRewardTransform, generator: torch.Generator | None = None,
                    factor_names: Sequence[str] | None = None, ranges: dict | None = None,
                    data: ExplorationData | None = None, keep: Sequence | None = None, heldout: bool = False,
                    progress=None) -> TensorDict:
    """Eq. 5's segment sets for every skill from one set of paired rollouts each, as the separability rounds
    make them: ``[C, W, 2V]`` anchors / positives / negatives under ``("segments", ...)``.

    For skill ``z``, the ``2V`` envs of ``env`` reset with every factor of ``factors`` at ``V`` values drawn in
    its range (:func:`paired_reset`, or :func:`paired_intervention_reset` over ``factor_names`` and ``ranges``
    when given: rows ``j`` and ``V + j`` share them) and roll ``length`` steps
    under ``z``; ``transform`` (a :class:`~mist_torchrl.exploration.SeparabilityRewardTransform`, its
    ``segment_length`` and ``window``) cuts the ``W`` segments and pairs them. ``C x 2V x length`` env steps,
    whatever the number of factors; the rollouts are appended to ``data`` (each row one trajectory).

    ``heldout=True`` (``num_envs`` a multiple of 4, at least 8): the first and the second half of the envs get the
    same paired reset of ``V = num_envs / 4`` values, so each skill has two rollout sets at the same values:
    ``[C, 2, W, 2V]`` (for :func:`score_skills` with ``split="heldout"``)."""
    n = env.batch_size[0]
    if heldout and not heldout_envs_ok(n):
        raise ValueError(f"heldout paired segments need a multiple of 4 envs, at least 8 (two paired sets of "
                         f">= 2 values), got {n}")
    rows = n // 2 if heldout else n
    sets = []
    for z in skills:
        reset = (paired_reset(env, factors, generator, num_envs=rows) if ranges is None
                 else paired_intervention_reset(rows, factor_names, factors, ranges, generator))
        if heldout:
            reset = torch.cat([reset, reset])
        roll = rollout_policy(skill_env(z.unsqueeze(0)), policy, length, reset)
        cut = (torch.stack([transform.segments(roll[:rows]), transform.segments(roll[rows:])]) if heldout
               else transform.segments(roll))
        sets.append(cut.cpu())
        _store(data, roll, keep, progress)
    return torch.stack(sets)


def reveal_horizon(env, factors: Sequence[str]) -> int | None:
    """Fewest steps after which every hidden factor of ``factors`` has shown in the observation of the
    factored POMDP ``env`` (a :class:`~mist_torchrl.envs.FactoredPOMDPEnv`): for each such factor, the noise-free
    dynamics (:meth:`~mist_torchrl.envs.FactoredPOMDPEnv.transition_mean`) from the middle of every factor's
    ``init`` range under each constant corner action in ``{-1, 1}^A``, the first step it is
    :meth:`~mist_torchrl.envs.FactoredPOMDPEnv.revealed`, the best action's; then the largest over factors.
    0 when none of ``factors`` is hidden; ``None`` when one does not show within an episode that way."""
    spec = env.spec_
    hidden = [f for f in factors if f in spec.hidden_factors]
    if not hidden:
        return 0
    if spec.action_dim > 12:
        raise ValueError(f"reveal_horizon tries 2^A constant actions; A={spec.action_dim} is too many")
    corners = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0])] * spec.action_dim).reshape(-1, spec.action_dim)
    start = torch.tensor([(f.init[0] + f.init[1]) / 2 for f in spec.factors], device=env.device)
    corners = corners.to(env.device)
    index = [spec.index(f) for f in hidden]
    x = start.expand(corners.shape[0], -1).clone()
    first = torch.full((corners.shape[0], len(index)), -1, dtype=torch.long)
    for t in range(1, spec.episode_length + 1):
        x = env.transition_mean(x, corners)
        shown = env.revealed(x, corners)[:, index].cpu()
        first = torch.where((first < 0) & shown, torch.full_like(first, t), first)
        if (first >= 0).any(0).all():
            break
    if not (first >= 0).any(0).all():
        return None
    return int(torch.where(first >= 0, first, spec.episode_length + 1).min(0).values.max())


def separability_lengths(horizon: int | None, *, episode_length: int, segment_length: int) -> dict[str, int]:
    """Default lengths of the paired intervention rollouts from a :func:`reveal_horizon` ``h``: ``rollout_length =
    min(episode_length, 2 h + k)`` (a skill at half the fastest speed still shows the factor before the end) and
    ``segment_window`` = the whole segments after ``h`` (``rollout_length - h``, down to a multiple of ``k``, at
    least ``k``: what a skill can show once it has reached the factor). ``h = None`` (never shows that way):
    the whole episode and every segment of it."""
    k = check_int("segment_length", segment_length)
    if horizon is None:
        length = episode_length
        return {"rollout_length": length, "segment_window": length // k * k}
    length = max(min(episode_length, 2 * horizon + k), k)
    window = max((length - horizon) // k * k, k)
    return {"rollout_length": length, "segment_window": window}


SCORINGS = ("per_factor", "joint")
"""How :func:`mist_probing` makes the candidates' segment sets: :func:`intervention_segments` (one set of
rollouts per skill and factor, one segment each) or :func:`paired_segments` (one set per skill, every factor
intervened at once, the segments of the window, as the separability rounds)."""
SCORING_ENCODERS = ("fresh", "library")
"""Which encoder scores the candidates: a fresh :class:`SegmentEncoder`, or the library's own (trained on its
separability rounds; ``separability_weight > 0``), each fine-tuned on the candidates' segments."""


def scoring_frames(scoring: str, *, candidates: int, factors: int, num_envs: int, rollout_length: int) -> int:
    """Env steps of mist's scoring rollouts."""
    check_choice("scoring", scoring, SCORINGS)
    return candidates * (factors if scoring == "per_factor" else 1) * num_envs * rollout_length


def choose_factors(choice, spec) -> list[str]:
    """mist's ``factors`` setting as a list: ``"all"`` (every factor of ``spec``), ``"hidden"`` (its hidden ones,
    what a probing scaffold is built to show) or the given names; ``spec`` has ``factor_names`` and
    ``hidden_factors`` (a factored spec, or the probing recipe's description of the RoboSuite scene)."""
    if choice == "all":
        return list(spec.factor_names)
    if choice == "hidden":
        return list(spec.hidden_factors)
    return list(choice)


def resolve_mist_lengths(env, *, factors: Sequence[str], segment_length: int, rollout_length: int | str = "auto",
                         segment_window: int | str | None = "auto",
                         episode_length: int | None = None) -> dict[str, int | None]:
    """mist's ``rollout_length`` and ``segment_window`` with ``"auto"`` resolved on the factored POMDP ``env`` (a
    :class:`~mist_torchrl.envs.FactoredPOMDPEnv`, or an env wrapping one as ``base_env``): from the
    :func:`reveal_horizon` ``h`` of ``factors`` through :func:`separability_lengths`; with an explicit
    ``rollout_length``, ``segment_window="auto"`` is ``rollout_length - h`` down to a multiple of ``segment_length``
    (at least one segment). ``segment_window=None`` is the whole rollout. ``env=None`` (or an env without a
    factored spec, such as the RoboSuite probing scene): no noise-free model gives ``h``, so ``auto`` is the whole
    episode of ``episode_length`` steps (``h = None``).

    Returns ``{"rollout_length", "segment_window", "reveal_horizon"}``."""
    base = getattr(env, "base_env", env)
    k = check_int("segment_length", segment_length)
    if base is None or not hasattr(base, "spec_"):
        if episode_length is None:
            raise ValueError("resolve_mist_lengths needs episode_length for an env without a factored spec")
        horizon = None
    else:
        horizon, episode_length = reveal_horizon(base, factors), base.spec_.episode_length
    auto = separability_lengths(horizon, episode_length=episode_length, segment_length=k)
    length = auto["rollout_length"] if rollout_length == "auto" else check_int("rollout_length", rollout_length)
    if segment_window == "auto":
        window = auto["segment_window"] if rollout_length == "auto" else max((length - (horizon or 0)) // k * k, k)
    else:
        window = None if segment_window is None else check_int("segment_window", segment_window)
    return {"rollout_length": length, "segment_window": window, "reveal_horizon": horizon}


def heldout_envs_ok(num_envs: int) -> bool:
    """Whether ``num_envs`` envs can roll out held-out scoring's two paired sets at the same values (each of
    ``num_envs / 4 >= 2`` values): a multiple of 4, at least 8."""
    return num_envs >= 8 and num_envs % 4 == 0


def resolve_scoring_split(scoring_split: str, *, scoring: str, num_envs: int) -> str:
    """mist's ``scoring_split`` with ``"auto"`` resolved: ``"heldout"`` where it can run (``scoring="joint"`` and
    ``num_envs`` a multiple of 4, at least 8: two paired rollout sets of ``num_envs / 4`` values), else
    ``"in_sample"``; an explicit choice is returned as it is."""
    check_choice("scoring_split", scoring_split, ("auto", *SCORING_SPLITS))
    check_choice("scoring", scoring, SCORINGS)
    if scoring_split != "auto":
        return scoring_split
    return "heldout" if scoring == "joint" and heldout_envs_ok(num_envs) else "in_sample"


def resolve_scoring_encoder(scoring_encoder: str, *, scoring: str, separability_weight: float) -> str:
    """mist's ``scoring_encoder`` with ``"auto"`` resolved: ``"library"`` (the library's own encoder) when the
    library has one (``separability_weight > 0``) and the scoring cuts its segments (``scoring="joint"``),
    else ``"fresh"``."""
    check_choice("scoring_encoder", scoring_encoder, ("auto", *SCORING_ENCODERS))
    check_choice("scoring", scoring, SCORINGS)
    if scoring_encoder != "auto":
        return scoring_encoder
    return "library" if separability_weight > 0 and scoring == "joint" else "fresh"


def paired_reset(env: EnvBase, factors: Sequence[str], generator: torch.Generator | None = None, *,
                 num_envs: int | None = None) -> TensorDict:
    """The paired intervention reset of ``env`` (batched, even ``num_envs >= 4``: rows ``j`` and ``V + j`` share
    their values) that :func:`paired_segments` and the separability rounds roll out from: the factored POMDP's
    ``factors`` drawn in their ``init`` ranges (:func:`paired_intervention_reset`), or the base env's own
    ``paired_intervention(num_envs, generator)`` when it has one (the RoboSuite probing scene,
    :class:`~mist_torchrl.envs.robosuite.ProbeSceneEnv`: one variant per pair, among those that change
    ``factors``). ``num_envs``: a reset of that many rows (default: ``env``'s batch)."""
    base = getattr(env, "base_env", env)
    n = env.batch_size[0] if num_envs is None else num_envs
    if hasattr(base, "paired_intervention"):
        return base.paired_intervention(n, generator, factors=factors)
    if not hasattr(base, "spec_"):
        raise ValueError(f"{type(base).__name__} takes no interventions: paired resets need the factored POMDP "
                         "or the RoboSuite probing scene (env.batched=true)")
    spec = base.spec_
    return paired_intervention_reset(n, spec.factor_names, factors, {f.name: f.init for f in spec.factors}, generator)


def paired_intervention_reset(num_envs: int, factor_names: Sequence[str], factors: Sequence[str], ranges: dict,
                              generator: torch.Generator | None = None) -> TensorDict:
    """A reset setting ``factors`` to ``V = num_envs / 2`` values drawn uniformly in their ``ranges``, the same in
    rows ``j`` and ``V + j`` (the pairs :class:`~mist_torchrl.exploration.SeparabilityRewardTransform` reads)."""
    if num_envs < 4 or num_envs % 2:
        raise ValueError(f"paired interventions need an even number of envs >= 4, got {num_envs}")
    v = num_envs // 2
    values = torch.zeros(num_envs, len(factor_names))
    mask = torch.zeros(num_envs, len(factor_names), dtype=torch.bool)
    for name in factors:
        low, high = ranges[name]
        j = list(factor_names).index(name)
        values[:, j] = (low + (high - low) * torch.rand(v, generator=generator)).repeat(2)
        mask[:, j] = True
    return TensorDict({(keys.INTERVENTION, "values"): values, (keys.INTERVENTION, "mask"): mask}, [num_envs])


def separability_library_phase(library: SkillLibrary, env: EnvBase, frames: int, *, data: ExplorationData,
                               factors: Sequence[str], rollout_length: int, frames_per_batch: int,
                               batches_per_round: int = 4, seed: int = 0, keep: Sequence | None = None,
                               progress=None) -> dict:
    """The skill library's training phase with segment separability in its reward (``library.separability_weight
    > 0``): ``frames`` env steps of ``env`` (the factored POMDP or the RoboSuite probing scene, batched, even
    ``num_envs >= 4``) alternating
    ``batches_per_round`` collector batches from the skill prior (SAC on the skill reward) with one round of
    paired intervention rollouts (``rollout_length`` steps of every env under one prior skill, ``factors``
    jointly set by :func:`paired_reset`), which :meth:`SkillLibrary.train_separability` scores and
    trains on. Every step is stored in ``data``; the steps that do not fill a round go to a last collection.

    Returns ``{"rounds", "round_frames", "separability_reward_first" / "_last" (per segment set, summed over a
    rollout), "separability_accuracy_last"}``."""
    n = env.batch_size[0]
    round_frames, chunk = n * rollout_length, batches_per_round * frames_per_batch
    rounds = frames // (chunk + round_frames)
    generator = torch.Generator().manual_seed(seed)
    skills = sample_skills(max(rounds, 1), library.skill_dim, generator)
    for i in range(rounds):
        collect(library.make_env(env), library.actor, chunk, frames_per_batch=frames_per_batch, data=data,
                on_batch=library.train_on, keep=keep, progress=progress)
        reset = paired_reset(env, factors, generator)
        roll = rollout_policy(library.make_env(env, skills[i:i + 1]), library.actor, rollout_length, reset)
        _store(data, roll, keep, progress)  # numbers the rollout's trajectories (a latent world model trains on it)
        library.train_separability(roll.clone())
    collect(library.make_env(env), library.actor, frames - rounds * (chunk + round_frames),
            frames_per_batch=frames_per_batch, data=data, on_batch=library.train_on, keep=keep, progress=progress)
    h = library.history
    return {"rounds": rounds, "round_frames": rounds * round_frames,
            "separability_reward_first": h["separability_reward"][0] if rounds else None,
            "separability_reward_last": h["separability_reward"][-1] if rounds else None,
            "separability_accuracy_last": h["separability_accuracy"][-1] if rounds else None}


def library_phase(library: SkillLibrary, env: EnvBase, frames: int, *, data: ExplorationData,
                  frames_per_batch: int, factors: Sequence[str] = (), rollout_length: int = 48, seed: int = 0,
                  keep: Sequence | None = None, progress=None) -> dict:
    """``frames`` env steps of the skill ``library`` acting and training on ``env``: plain collection with
    ``separability_weight = 0`` (today's METRA / DIAYN), else :func:`separability_library_phase` over
    ``factors``. Returns the separability stats (``{}`` without)."""
    if library.separability_weight <= 0:
        collect(library.make_env(env), library.actor, frames, frames_per_batch=frames_per_batch, data=data,
                on_batch=library.train_on, keep=keep, progress=progress)
        return {}
    if not factors:
        raise ValueError("separability_weight > 0 needs the factors to intervene on")
    return separability_library_phase(library, env, frames, data=data, factors=factors,
                                      rollout_length=rollout_length, frames_per_batch=frames_per_batch, seed=seed,
                                      keep=keep, progress=progress)


def mist_phase_frames(frames: int, *, frames_per_batch: int, probing_fraction: float, scoring: int) -> dict[str, int]:
    """Env steps of mist's parts out of ``frames``: ``library`` (skill training: ``1 - probing_fraction`` of
    them, in whole batches of ``frames_per_batch``), ``scoring`` (the intervention rollouts) and ``probing``
    (the kept skills: the rest, negative when the scoring rollouts do not fit)."""
    library = int((1.0 - probing_fraction) * frames) // frames_per_batch * frames_per_batch
    return {"library": library, "scoring": scoring, "probing": frames - library - scoring}


def mist_probing(library: SkillLibrary, env: EnvBase, frames: int, *, data: ExplorationData, candidates: int,
                 factors: Sequence[str], rollout_length: int, segment_length: int, segment_at: str = "end",
                 keep_skills: int = 1, encoder_dim: int = 32, encoder_hidden: int = 256, encoder_updates: int = 200,
                 encoder_lr: float = 1e-3, seed: int = 0, frames_per_batch: int, keep: Sequence | None = None,
                 scoring: str = "per_factor", scoring_encoder: str = "fresh", segment_window: int | None = None,
                 scoring_split: str = "in_sample", progress=None) -> dict:
    """MIST's probing phase on a trained skill ``library`` (``env``: the factored POMDP, batched, even
    ``num_envs >= 4``; or the RoboSuite probing scene with ``scoring="joint"``): ``candidates`` skills from the
    prior, rolled out from interventions on ``factors``
    (``scoring="per_factor"``: :func:`intervention_segments`, one segment at ``segment_at``; ``"joint"``:
    :func:`paired_segments`, the segments of the last ``segment_window`` steps; stored in ``data``), scored
    by segment separability (:func:`score_skills`; ``scoring_encoder="library"``: the library's own encoder,
    fine-tuned; ``scoring_split``: on the segments the encoder trained on, or on held-out rollout pairs), then ``frames`` more env steps under the best ``keep_skills`` of them (stored in ``data``).

    Returns ``{"skills": [keep_skills, d_z], "scores": [candidates], "order": [candidates] (best first),
    "separability": {...}, "scoring_batches": the batches of ``data`` the scoring rollouts added}``."""
    check_choice("scoring", scoring, SCORINGS)
    check_choice("scoring_encoder", scoring_encoder, SCORING_ENCODERS)
    check_choice("scoring_split", scoring_split, SCORING_SPLITS)
    if scoring_split == "heldout" and (scoring != "joint" or not heldout_envs_ok(env.batch_size[0])):
        raise ValueError(f"scoring_split='heldout' needs scoring='joint' and a multiple of 4 envs, at least 8 (two "
                         f"paired rollout sets at the same values), got scoring={scoring!r} with "
                         f"{env.batch_size[0]} envs; use scoring_split='in_sample'")
    if scoring_encoder == "library" and library.separability_weight <= 0:
        raise ValueError("scoring_encoder='library' needs a library with separability_weight > 0 (its encoder)")
    pool = prior_skills(candidates, library.skill_dim, seed)
    before = len(data.batches)
    skill_env = lambda z: library.make_env(env, z)  # noqa: E731
    if scoring == "per_factor":
        base = getattr(env, "base_env", env)
        if not hasattr(base, "spec_"):
            raise ValueError(f"scoring='per_factor' intervenes on one factored-POMDP factor at a time; "
                             f"{type(base).__name__} has no factor ranges: use scoring='joint'")
        names, ranges = list(base.spec_.factor_names), {f.name: f.init for f in base.spec_.factors}
        segments = intervention_segments(
            env, library.actor, skill_env, pool, factors, factor_names=names, ranges=ranges, length=rollout_length,
            segment_length=segment_length, segment_at=segment_at, data=data, keep=keep, progress=progress)
    else:
        transform = (library.separability_reward if scoring_encoder == "library" else
                     SeparabilityRewardTransform(nn.Identity(), segment_length, window=segment_window))
        if scoring_encoder == "library" and (transform.segment_length, transform.window) != (segment_length,
                                                                                              segment_window):
            raise ValueError(f"the library cuts segments of {transform.segment_length} steps in a window of "
                             f"{transform.window}, not segment_length={segment_length}, "
                             f"segment_window={segment_window}")
        segments = paired_segments(env, library.actor, skill_env, pool, factors, length=rollout_length,
                                   transform=transform,
                                   generator=torch.Generator().manual_seed(seed + 1), data=data, keep=keep,
                                   heldout=scoring_split == "heldout", progress=progress)
    scored = len(data.batches) - before
    own = {"encoder": library.encoder, "optimizer": library.encoder_optimizer} if scoring_encoder == "library" else {}
    scores, sep = score_skills(segments, encoder_dim=encoder_dim, hidden=encoder_hidden, updates=encoder_updates,
                               lr=encoder_lr, seed=seed, split=scoring_split, **own)
    order = torch.argsort(scores)
    skills = pool[order[:keep_skills]]
    collect(library.make_env(env, skills), library.actor, frames, frames_per_batch=frames_per_batch, data=data,
            keep=keep, progress=progress)
    return {"skills": skills, "scores": scores, "order": order, "separability": sep, "scoring_batches": scored}


def explore(method: str, env: EnvBase, frames: int, *, frames_per_batch: int, library: SkillLibrary | None = None,
            mist: dict | None = None, keep: Sequence | None = None, seed: int = 0,
            progress=None) -> tuple[ExplorationData, dict]:
    """``frames`` env steps of ``env`` collected by one exploration ``method`` of :data:`METHODS` (a probing
    phase): ``random`` / ``curious_replay``: uniform random actions (Curious Replay acts on the world model's
    replay, not on collection); ``diayn`` / ``metra`` / ``plan2explore``: ``library`` (a :class:`SkillLibrary`
    or :class:`DisagreementExplorer`) acts and trains after every batch; ``mist``: the skill ``library``
    trains on the first ``1 - mist["probing_fraction"]`` of the steps, then :func:`mist_probing` (``mist``:
    its keyword arguments, ``scoring`` steps = ``candidates x factors x num_envs x rollout_length``) spends
    the rest.

    Returns the batches (``[num_envs, time]``, only the ``keep`` keys, trajectory ids distinct across parts)
    and a stats dict."""
    check_choice("method", method, METHODS)
    data, stats = ExplorationData(), {"method": method}
    if method in ("random", "curious_replay"):
        collect(env, None, frames, frames_per_batch=frames_per_batch, data=data, keep=keep, progress=progress)
    elif method != "mist":
        if library is None:
            raise ValueError(f"method={method!r} needs its library (SkillLibrary or DisagreementExplorer)")
        collect(library.make_env(env), library.actor, frames, frames_per_batch=frames_per_batch, data=data,
                on_batch=library.train_on, keep=keep, progress=progress)
        stats["updates"] = library.updates
    else:
        if library is None or mist is None:
            raise ValueError("method='mist' needs a skill library and the mist keyword arguments")
        mist = dict(mist)
        fraction = mist.pop("probing_fraction")
        n = env.batch_size[0]
        scoring = scoring_frames(mist.get("scoring", "per_factor"), candidates=mist["candidates"],
                                 factors=len(mist["factors"]), num_envs=n, rollout_length=mist["rollout_length"])
        split = mist_phase_frames(frames, frames_per_batch=frames_per_batch, probing_fraction=fraction,
                                  scoring=scoring)
        if split["library"] <= 0 or split["probing"] < 0:
            raise ValueError(f"mist cannot split {frames} env steps: {split} (library > 0, probing >= 0)")
        sep = library_phase(library, env, split["library"], data=data, frames_per_batch=frames_per_batch,
                            factors=mist["factors"], rollout_length=mist["rollout_length"], seed=seed, keep=keep,
                            progress=progress)
        stats.update({f"library_{k}": v for k, v in sep.items()})
        phase = mist_probing(library, env, split["probing"], data=data, seed=seed, frames_per_batch=frames_per_batch,
                             keep=keep, progress=progress, **mist)
        stats.update(split, updates=library.updates, candidate_scores=[round(float(x), 4) for x in phase["scores"]],
                     kept=[int(i) for i in phase["order"][:len(phase["skills"])]], **phase["separability"])
    if data.frames != frames:
        raise RuntimeError(f"{method} collected {data.frames} env steps, not {frames}")
    if library is not None and library.history["intrinsic_reward"]:
        rewards = library.history["intrinsic_reward"]
        stats["intrinsic_reward_last"] = rewards[-1]
    return data, stats


def train_world_model(parts, data: ExplorationData, *, updates: int, batch_size: int, seq_len: int,
                      model_lr: float, device: torch.device | str = "cpu", progress=None,
                      curious_replay: dict | None = None) -> dict[str, float]:
    """``updates`` DreamerV3 world-model steps (model loss only: no actor, value or imagination) on every
    stored transition of ``data`` (:class:`~mist_torchrl.adaptation.WorldModelAdapter`; with ``curious_replay``,
    a dict of its keyword arguments, Curious Replay's
    :class:`~mist_torchrl.exploration.curious_replay.CuriousReplayAdapter`)."""
    kwargs = {"batch_size": batch_size, "seq_len": seq_len, "size": data.frames + 1, "model_lr": model_lr,
              "device": device}
    adapter = (WorldModelAdapter(parts, **kwargs) if curious_replay is None
               else CuriousReplayAdapter(parts, **curious_replay, **kwargs))
    for batch in data.batches:
        adapter.extend(batch)
    chunk, done, metrics = max(updates // 20, 1), 0, {}
    while done < updates:
        step = min(chunk, updates - done)
        metrics = adapter.update(step)
        done += step
        if progress is not None:
            progress.update(step)
    return metrics


@torch.no_grad()
def posterior_features(parts, rollout: TensorDictBase, device: torch.device | str = "cpu") -> torch.Tensor:
    """``[N * T, state_dim + belief_dim]``: the world model's posterior over each whole rollout ``[N, T]``
    (posterior class probabilities of ``z`` and the belief ``h`` after each observation)."""
    n, t = rollout.shape[:2]
    present = set(rollout.keys(True))
    sample = rollout.select(*[k for k in replay_keys(parts.loss) if k in present])
    sample = sample.to(device)
    sample.update(parts.sample_template(n, t, device))
    out = parts.world_model(sample)
    belief = out.get(("next", keys.BELIEF))
    probs = parts.posterior_probs(out.get(("next", parts.obs_key)), belief)
    return torch.cat([probs, belief], -1).reshape(n * t, -1).cpu()


SEGMENT_AT = ("start", "end")
"""Where :func:`intervention_segments` cuts the segment from each rollout."""
PROBE_INITS = ("env", "uniform")
"""Where probe episodes start: the env's own reset draw, or every factor uniform on ``[-1, 1]``."""


def uniform_factor_reset(num_envs: int, num_factors: int) -> TensorDict:
    """A reset tensordict setting every factor of every env uniformly on ``[-1, 1]`` (an intervention on all
    factors, through ``("intervention", ...)``), from the global RNG."""
    values = torch.rand(num_envs, num_factors) * 2 - 1
    mask = torch.ones(num_envs, num_factors, dtype=torch.bool)
    return TensorDict({(keys.INTERVENTION, "values"): values, (keys.INTERVENTION, "mask"): mask}, [num_envs])


def probe_world_model(parts, env: EnvBase, *, steps: int, seed: int = 0, probe_steps: int = 1500,
                      init: str = "env", device: torch.device | str = "cpu", rounds: int = 1,
                      env_seed: int | None = None) -> dict[str, float]:
    """R^2 per factor of the trained world model on fresh random-action rollouts of ``env`` (each row one
    episode from a random factor configuration: the env's reset draw, ``init="env"``, or every factor
    uniform on ``[-1, 1]``, ``init="uniform"``, which reaches the states a scaffold's spec starts away
    from), plus ``"average"`` (their mean over the factors with an R^2: a factor constant on the held-out
    episodes has none). ``rounds``: roll ``env`` out that many times (``rounds x num_envs`` episodes from
    ``num_envs`` simulators, for simulators too heavy to hold one per episode). ``env_seed``: re-seed ``env``
    first, so every call probes the same episodes."""
    check_choice("init", init, PROBE_INITS)
    check_int("rounds", rounds)
    torch.manual_seed(seed)
    if env_seed is not None:
        env.set_seed(env_seed)
    base = getattr(env, "base_env", env)  # the factored POMDP under the suite's transforms
    if init == "uniform" and not hasattr(base, "reset_with"):
        raise ValueError(f"init='uniform' needs a factored POMDP (reset_with), got {type(base).__name__}")
    rollouts = []
    for _ in range(rounds):
        reset = uniform_factor_reset(env.batch_size[0], base.spec_.num_factors) if init == "uniform" else None
        rollouts.append(rollout_policy(env, None, steps, reset))
    rollout = rollouts[0] if rounds == 1 else torch.cat(rollouts, 0)
    features = posterior_features(parts, rollout, device)
    factors = rollout.get(("next", keys.STATE_FACTORS)).reshape(features.shape[0], -1)
    episode = torch.arange(rollout.shape[0]).unsqueeze(-1).expand(rollout.shape[:2]).reshape(-1)
    names = list(env.suite_info.factor_names)
    r2 = probe_r2(features, factors, names=names, seed=seed, groups=episode, steps=probe_steps)
    defined = [r2[n] for n in names if not math.isnan(r2[n])]  # nan: constant on the held-out episodes
    r2["average"] = sum(defined) / len(defined) if defined else float("nan")
    return r2


@torch.no_grad()
def revealed_fraction(env, data: ExplorationData) -> dict[str, float]:
    """Share of the env steps in ``data`` after which each hidden factor of the factored POMDP ``env`` showed
    in the observation (:meth:`~mist_torchrl.envs.FactoredPOMDPEnv.revealed` on the stored
    ``("next", "state_factors")`` and ``"action"``): whether a method's data performs the revealing actions.
    ``{}`` for a spec without hidden factors."""
    hidden = list(env.spec_.hidden_factors)
    if not hidden:
        return {}
    index = [env.factor_names.index(h) for h in hidden]
    shown = torch.zeros(len(hidden))
    for batch in data.batches:
        factors = batch.get(("next", keys.STATE_FACTORS))[..., :env.spec_.num_factors]
        shown += env.revealed(factors.to(env.device), batch.get(keys.ACTION).to(env.device))[..., index].reshape(
            -1, len(hidden)).sum(0).float().cpu()
    return {h: round(float(v) / max(data.frames, 1), 5) for h, v in zip(hidden, shown)}


@torch.no_grad()
def coverage(env: EnvBase, policy, factor_index: Sequence[int], *, steps: int) -> float:
    """Mean over ``factor_index`` of the standard deviation of the factor's values over every state a
    rollout of ``policy`` (``None``: uniform random actions) visits in ``env``: how far the states reach."""
    rollout = rollout_policy(env, policy, steps)
    values = rollout.get(("next", keys.STATE_FACTORS))[..., list(factor_index)].reshape(-1, len(factor_index))
    return float(values.std(0).mean())


@torch.no_grad()
def observation_standardizer(env: EnvBase, *, steps: int, min_scale: float = 1e-2) -> ObservationNorm:
    """TorchRL's ``ObservationNorm`` standardising ``"observation"`` per dimension with the mean and std of ``steps``
    uniform-random steps of ``env`` (every env row; the std floored at ``min_scale``, so a dimension that barely
    moves in those steps, a cube's quaternion before any rotation, is not blown up later). The probing table puts
    it on the RoboSuite scene, whose state mixes joint velocities (std about 10) with cube positions (about 0.08):
    under DreamerV3's symlog reconstruction alone the world model leaves the small ones out."""
    roll = rollout_policy(env, None, steps)
    obs = roll.get(("next", keys.OBSERVATION))
    obs = obs.reshape(-1, obs.shape[-1]).float()
    return ObservationNorm(loc=obs.mean(0), scale=obs.std(0).clamp_min(min_scale), in_keys=[keys.OBSERVATION],
                           standard_normal=True)


def prior_skills(n: int, dim: int, seed: int) -> torch.Tensor:
    """``n`` candidate skills from ``Unif(S^{d-1})`` on a seeded stream."""
    return sample_skills(n, dim, torch.Generator().manual_seed(seed))
