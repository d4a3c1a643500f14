"""The curriculum over environment-task pairs (the paper's Eq. 6 and its UED-style scheduler)."""

from mist_torchrl.curriculum.scheduler import (
    CurriculumChoice,
    boltzmann,
    choose_task,
    ensemble_disagreement,
    normalize_scores,
)

__all__ = ["CurriculumChoice", "boltzmann", "choose_task", "ensemble_disagreement", "normalize_scores"]
