"""The curriculum over environment-task pairs (the paper's Eq. 6 and its UED-style scheduler)."""

from mist_torchrl.curriculum.scheduler import (
    CurriculumChoice,
    boltzmann,
    choose_task,
    ensemble_disagreement,
    normalize_scores,
)
from mist_torchrl.curriculum.tasks import (
    CARRY,
    TaskScorer,
    carry_agent,
    latent_transitions,
    score_candidates,
    world_model_error,
)

__all__ = ["CARRY", "CurriculumChoice", "TaskScorer", "boltzmann", "carry_agent", "choose_task", "ensemble_disagreement",
           "latent_transitions", "normalize_scores", "score_candidates", "world_model_error"]
