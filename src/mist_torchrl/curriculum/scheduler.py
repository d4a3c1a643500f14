"""The curriculum's scheduling rule (the paper's Appendix "Details on Curriculum Learning"), as pure functions.

Per environment-task pair ``T`` a score ``C_T`` (Eq. 6: the ensemble disagreement ``Delta_T`` on ``T``'s own
buffer, plus the reward head's NLL there) is min-max normalised over the pairs,

    C~_T = (C_T - min_T' C_T') / (max_T' C_T' - min_T' C_T' + eps),

and turned into a Boltzmann distribution with temperature ``eta``, ``p_eta(T) = softmax(C~ / eta)``. The next pair
is drawn from ``p_eta``, except with probability ``p_dr``, or whenever some pair's buffer is still empty, when it
is drawn uniformly (the paper's domain randomisation over the pairs). The paper's values (its curriculum table):
``eta=0.1``, ``p_dr=0.3``, ``eps=1e-6``.

Nothing here knows of world models: the scores come in as a tensor, so the rule is testable alone, and
:func:`ensemble_disagreement` turns an ensemble's predictions into ``Delta_T``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["CurriculumChoice", "boltzmann", "choose_task", "ensemble_disagreement", "normalize_scores"]


def _scores(scores) -> torch.Tensor:
    scores = torch.as_tensor(scores, dtype=torch.float64)
    if scores.ndim != 1 or scores.numel() == 0:
        raise ValueError(f"scores must be one score per task, a non-empty 1-d tensor, got shape {tuple(scores.shape)}")
    if not torch.isfinite(scores).all():
        raise ValueError(f"scores must be finite, got {scores.tolist()}")
    return scores


def normalize_scores(scores, *, eps: float = 1e-6) -> torch.Tensor:
    """Min-max normalisation over the tasks: ``(C - min C) / (max C - min C + eps)``, in ``[0, 1)``; all zeros
    when every task scores the same."""
    if eps <= 0:
        raise ValueError(f"eps={eps!r} is out of range: valid: > 0")
    scores = _scores(scores)
    return (scores - scores.min()) / (scores.max() - scores.min() + eps)


def boltzmann(scores, *, eta: float = 0.1, eps: float = 1e-6) -> torch.Tensor:
    """``p_eta(T) = exp(C~_T / eta) / sum_T' exp(C~_T' / eta)`` of the normalised scores (:func:`normalize_scores`).
    ``eta -> 0`` puts all mass on the hardest task(s), ``eta -> inf`` is uniform."""
    if not eta > 0:
        raise ValueError(f"eta={eta!r} is out of range: valid: > 0")
    return torch.softmax(normalize_scores(scores, eps=eps) / eta, dim=0)


@dataclass(frozen=True)
class CurriculumChoice:
    """One scheduling decision: the task drawn, how (``"boltzmann"`` or ``"random"``), and ``p_eta``."""

    task: int
    mode: str
    probs: torch.Tensor


def choose_task(scores, buffer_sizes, *, eta: float = 0.1, p_dr: float = 0.3, eps: float = 1e-6,
                generator: torch.Generator | None = None) -> CurriculumChoice:
    """The next task: uniform with probability ``p_dr`` or when any ``buffer_sizes`` entry is 0 (the paper's
    domain randomisation), else drawn from :func:`boltzmann` of ``scores``. ``generator`` makes it reproducible."""
    if not 0.0 <= p_dr <= 1.0:
        raise ValueError(f"p_dr={p_dr!r} is out of range: valid: 0..1")
    sizes = torch.as_tensor(buffer_sizes)
    scores = _scores(scores)
    if sizes.shape != scores.shape:
        raise ValueError(f"buffer_sizes must have one entry per task ({scores.numel()}), got {sizes.tolist()}")
    probs = boltzmann(scores, eta=eta, eps=eps)
    u = torch.rand((), generator=generator, dtype=torch.float64)
    if u < p_dr or bool((sizes == 0).any()):
        task = int(torch.randint(scores.numel(), (), generator=generator))
        return CurriculumChoice(task=task, mode="random", probs=probs)
    task = int(torch.multinomial(probs, 1, generator=generator))
    return CurriculumChoice(task=task, mode="boltzmann", probs=probs)


def ensemble_disagreement(predictions: torch.Tensor) -> torch.Tensor:
    """``Delta = E_batch[Tr Cov_m f_m(s, a)]`` of ensemble predictions ``[M, *batch, D]``: the members' population
    variance summed over the output dimensions (the trace of their covariance), averaged over the batch. A scalar;
    0 when the members agree."""
    if predictions.ndim < 2 or predictions.shape[0] < 2:
        raise ValueError(f"predictions must be [members >= 2, *batch, D], got {tuple(predictions.shape)}")
    # (x - mean)^2 by hand: torch's var(0) on [5, 16, 15, 128] took about 5 ms on one CPU thread, this 0.17 ms
    # (benchmarks/curriculum_cost.py's measurement); the same population variance.
    centred = predictions - predictions.mean(0)
    return centred.pow(2).mean(0).sum(-1).mean()
