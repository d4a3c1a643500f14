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
pi(a | s, z) + SAC, probing  :class:`SkillLibrary`,              ``"skill_input"``
table (tab:representation)   :mod:`~.probing`
===========================  ==================================  ===================================

Each reward transform holds the same network instance as the loss that trains it (TorchRL's RND pattern).
"""

from mist_torchrl.exploration.curious_replay import (
    CuriousReplayAdapter,
    prioritized_sequence_replay_buffer,
    sequence_model_loss,
)
from mist_torchrl.exploration.diayn import DIAYNLoss, DIAYNRewardTransform, SkillDiscriminator, vmf_log_normalizer
from mist_torchrl.exploration.ensemble import DisagreementRewardTransform, EnsembleLoss, EnsembleMLP, disagreement
from mist_torchrl.exploration.latent import LATENT, LatentWorldModel, WorldModelLatent
from mist_torchrl.exploration.metra import METRALoss, METRARewardTransform, mean_pairwise_distance, metra_reward
from mist_torchrl.exploration.probing import (
    METHODS,
    SKILL_INPUT,
    DisagreementExplorer,
    ExplorationData,
    SkillLibrary,
    SkillSetTransform,
    controllable_factors,
    intervention_segments,
    probe_world_model,
    score_skills,
)
from mist_torchrl.exploration.rewards import SkillRewardTransform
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

__all__ = [
    "INTRINSIC_REWARD",
    "LATENT",
    "METHODS",
    "SEGMENTS",
    "SEPARABILITY_REWARD",
    "SKILL",
    "SKILL_DIM",
    "SKILL_INPUT",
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
    "SegmentEncoder",
    "SegmentSeparabilityLoss",
    "SeparabilityRewardTransform",
    "SkillDiscriminator",
    "SkillLibrary",
    "SkillRewardTransform",
    "SkillSetTransform",
    "SkillTransform",
    "WorldModelLatent",
    "controllable_factors",
    "disagreement",
    "intervention_segments",
    "mean_pairwise_distance",
    "metra_reward",
    "prioritized_sequence_replay_buffer",
    "probe_world_model",
    "sample_skills",
    "score_skills",
    "segment_infonce",
    "sequence_model_loss",
    "skill_log_prior",
    "vmf_log_normalizer",
]
