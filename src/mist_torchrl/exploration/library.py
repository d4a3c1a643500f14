"""The explorers' runtime: skill libraries ``pi(a | o, z)`` trained by TorchRL's ``SACLoss`` on DIAYN's or
METRA's intrinsic reward (:class:`SkillLibrary`), and Plan2Explore's policy on an ensemble's disagreement
(:class:`DisagreementExplorer`, the same SAC code without a skill).

What the networks read: the raw observation (concatenated with the skill for the policy), or with
``latent=`` (:class:`~mist_torchrl.exploration.latent.LatentWorldModel`) the posterior ``[s, h]`` of a world model of
the explorer's own, trained on the explorer's batches and never by a skill loss (paper Appendix C). Departures still
to close (issue 11): the separability loss
updates the skill policy only when asked (``SkillLibrary(separability_weight > 0)``: paired intervention rounds
whose Eq. 5 score joins the skill reward); Plan2Explore's ensemble reads the raw observation and predicts the
next one unless it gets ``latent=`` too.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import CatTensors, Compose, EnvBase, TransformedEnv
from torchrl.objectives import SACLoss, SoftUpdate

from mist_torchrl import keys
from mist_torchrl.exploration._checks import check_choice, check_int
from mist_torchrl.exploration.diayn import DIAYNLoss, DIAYNRewardTransform, SkillDiscriminator
from mist_torchrl.exploration.ensemble import DisagreementRewardTransform, EnsembleLoss, EnsembleMLP
from mist_torchrl.exploration.latent import LATENT, LatentWorldModel
from mist_torchrl.exploration.metra import METRALoss, METRARewardTransform
from mist_torchrl.exploration.separability import (
    SEPARABILITY_REWARD,
    SegmentEncoder,
    SegmentSeparabilityLoss,
    SeparabilityRewardTransform,
)
from mist_torchrl.exploration.skills import INTRINSIC_REWARD, SKILL, SkillTransform
from mist_torchrl.policies import mlp_actor, mlp_qvalue

__all__ = ["SKILL_LIBRARIES", "DisagreementExplorer", "SkillLibrary", "SkillSetTransform"]


SKILL_LIBRARIES = ("diayn", "metra")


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
            :class:`~mist_torchrl.exploration.SeparabilityRewardTransform` and :func:`~.phase.separability_lengths`.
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
        self._init_sac(keys.SKILL_INPUT, in_dim + skill_dim, action_spec, num_cells=num_cells, depth=depth, lr=lr,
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
            CatTensors(in_keys=[self.obs_key, SKILL], out_key=keys.SKILL_INPUT, del_keys=False)), auto_unwrap=False)

    def relabel(self, batch: TensorDictBase) -> TensorDictBase:
        """The current networks' skill reward; with ``separability_weight`` plus ``w`` times the stored
        separability reward (computed when the rollouts were collected, as RND's reward is)."""
        batch = self.reward(batch)
        if self.separability_weight > 0:
            reward = batch.get(("next", INTRINSIC_REWARD)) + self.separability_weight * batch.get(
                ("next", SEPARABILITY_REWARD))
            batch.set(("next", INTRINSIC_REWARD), reward)
        return batch

    _STORED = (SKILL, keys.SKILL_INPUT, keys.ACTION, ("next", SKILL), ("next", keys.SKILL_INPUT),
               ("next", INTRINSIC_REWARD), ("next", SEPARABILITY_REWARD), ("next", "done"), ("next", "terminated"))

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
        distinct from earlier batches', as :func:`~.collection.collect` and
        :class:`~.collection.ExplorationData` number them)."""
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
