"""Agentic exploration (paper Section 3.2, Eq. 4-5; Appendices C and D.2): the skill prior, DIAYN and
METRA skill rewards, and segment separability.

===========================  ==================================  ===================================
paper                        object                              key
===========================  ==================================  ===================================
z ~ Unif(S^{d-1})            :class:`SkillTransform`,            ``"skill"``,
                             :func:`sample_skills`               ``("skill_state", "steps")``
q(z | s) (DIAYN)             :class:`SkillDiscriminator`,        reads ``("next", "observation")``
                             :class:`DIAYNLoss`
log q(z|s') - log p(z)       :class:`DIAYNRewardTransform`       ``("next", "intrinsic_reward")``
phi, lambda (METRA)          :class:`METRALoss`                  reads ``"observation"``, ``("next", ...)``
(phi(s') - phi(s))^T z       :class:`METRARewardTransform`       ``("next", "intrinsic_reward")``
phi_xi, L_cl (Eq. 5)         :class:`SegmentEncoder`,            ``("segments", "anchor" | "positive"
                             :func:`segment_infonce`,             | "negatives")``
                             :class:`SegmentSeparabilityLoss`
log(1+N) - L_cl per segment,  :class:`SeparabilityRewardTransform` ``("next", "separability_reward")``
  spread over its k steps
Plan2Explore ensemble         :class:`EnsembleMLP`,                ``("next", "intrinsic_reward")``
  disagreement               :class:`EnsembleLoss`,
                             :class:`DisagreementRewardTransform`
Curious Replay               :class:`CuriousReplayAdapter`,      TorchRL ``PrioritizedSliceSampler``
                             :func:`prioritized_sequence_replay_buffer`
s_t ~ q(s | o_t, h_t) read    :class:`WorldModelLatent`,           ``"wm_latent"``
  by the explorers           :class:`LatentWorldModel`
pi(a | s, z) + SAC           :class:`SkillLibrary`,              ``"skill_input"``
                             :class:`DisagreementExplorer`       (:mod:`~.library`)
exploration phase, budget    :func:`explore`,                    :mod:`~.phase`, :mod:`~.collection`
                             :class:`ExplorationData`
MIST intervention scoring    :func:`mist_probing`,               :mod:`~.scoring`
                             :func:`score_skills`
probing table's WM probes    :func:`train_world_model`,          :mod:`~.wm_probes` (evaluation)
  (tab:representation)       :func:`probe_world_model`
the probing table's loop     :func:`probing_table`,              :mod:`~.table`
                             :class:`ProbingScene`
===========================  ==================================  ===================================

Each reward transform holds the same network instance as the loss that trains it (TorchRL's RND pattern).
"""

from mist_torchrl.exploration.collection import ExplorationData, collect, rollout_policy
from mist_torchrl.exploration.curious_replay import (
    CuriousReplayAdapter,
    prioritized_sequence_replay_buffer,
    sequence_model_loss,
)
from mist_torchrl.exploration.diayn import DIAYNLoss, DIAYNRewardTransform, SkillDiscriminator, vmf_log_normalizer
from mist_torchrl.exploration.ensemble import DisagreementRewardTransform, EnsembleLoss, EnsembleMLP, disagreement
from mist_torchrl.exploration.latent import LATENT, LatentWorldModel, WorldModelLatent
from mist_torchrl.exploration.library import SKILL_LIBRARIES, DisagreementExplorer, SkillLibrary, SkillSetTransform
from mist_torchrl.exploration.metra import METRALoss, METRARewardTransform, mean_pairwise_distance, metra_reward
from mist_torchrl.exploration.phase import (
    METHODS,
    choose_factors,
    explore,
    library_phase,
    mist_phase_frames,
    resolve_mist_lengths,
    reveal_horizon,
    separability_lengths,
    separability_library_phase,
)
from mist_torchrl.exploration.rewards import SkillRewardTransform
from mist_torchrl.exploration.scoring import (
    SCORING_ENCODERS,
    SCORING_SPLITS,
    SCORINGS,
    SEGMENT_AT,
    heldout_envs_ok,
    intervention_segments,
    mist_probing,
    paired_intervention_reset,
    paired_reset,
    paired_segments,
    prior_skills,
    resolve_scoring_encoder,
    resolve_scoring_split,
    score_skills,
    scoring_frames,
)
from mist_torchrl.exploration.separability import (
    SEGMENTS,
    SEPARABILITY_REWARD,
    SegmentEncoder,
    SegmentSeparabilityLoss,
    SeparabilityRewardTransform,
    segment_infonce,
)
from mist_torchrl.exploration.skills import (
    INTRINSIC_REWARD,
    SKILL,
    SKILL_DIM,
    SKILL_STEPS,
    SkillTransform,
    sample_skills,
    skill_log_prior,
)
from mist_torchrl.exploration.table import ProbingScene, probing_table
from mist_torchrl.exploration.wm_probes import (
    PROBE_INITS,
    controllable_factors,
    coverage,
    observation_standardizer,
    posterior_features,
    probe_world_model,
    revealed_fraction,
    train_world_model,
    uniform_factor_reset,
)
from mist_torchrl.keys import SKILL_INPUT

__all__ = [
    "INTRINSIC_REWARD",
    "LATENT",
    "METHODS",
    "PROBE_INITS",
    "SCORINGS",
    "SCORING_ENCODERS",
    "SCORING_SPLITS",
    "SEGMENTS",
    "SEGMENT_AT",
    "SEPARABILITY_REWARD",
    "SKILL",
    "SKILL_DIM",
    "SKILL_INPUT",
    "SKILL_LIBRARIES",
    "SKILL_STEPS",
    "CuriousReplayAdapter",
    "DIAYNLoss",
    "DIAYNRewardTransform",
    "DisagreementExplorer",
    "DisagreementRewardTransform",
    "EnsembleLoss",
    "EnsembleMLP",
    "ExplorationData",
    "LatentWorldModel",
    "METRALoss",
    "METRARewardTransform",
    "ProbingScene",
    "SegmentEncoder",
    "SegmentSeparabilityLoss",
    "SeparabilityRewardTransform",
    "SkillDiscriminator",
    "SkillLibrary",
    "SkillRewardTransform",
    "SkillSetTransform",
    "SkillTransform",
    "WorldModelLatent",
    "choose_factors",
    "collect",
    "controllable_factors",
    "coverage",
    "disagreement",
    "explore",
    "heldout_envs_ok",
    "intervention_segments",
    "library_phase",
    "mean_pairwise_distance",
    "metra_reward",
    "mist_phase_frames",
    "mist_probing",
    "observation_standardizer",
    "paired_intervention_reset",
    "paired_reset",
    "paired_segments",
    "posterior_features",
    "prior_skills",
    "prioritized_sequence_replay_buffer",
    "probe_world_model",
    "probing_table",
    "resolve_mist_lengths",
    "resolve_scoring_encoder",
    "resolve_scoring_split",
    "reveal_horizon",
    "revealed_fraction",
    "rollout_policy",
    "sample_skills",
    "score_skills",
    "scoring_frames",
    "segment_infonce",
    "separability_lengths",
    "separability_library_phase",
    "sequence_model_loss",
    "skill_log_prior",
    "train_world_model",
    "uniform_factor_reset",
    "vmf_log_normalizer",
]
