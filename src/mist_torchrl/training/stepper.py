"""The learner step that refuses non-finite losses, seeding, env closing."""

from __future__ import annotations

import contextlib
import random
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3OptimizationStepper

__all__ = ["CheckedOptimizationStepper", "NonFiniteLossError", "check_finite", "closing_env", "seed_everything"]


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy and torch (every device)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@contextlib.contextmanager
def closing_env(env):
    """``with closing_env(env):`` closes ``env`` (and a ``ParallelEnv``'s worker processes) on exit."""
    try:
        yield env
    finally:
        if not env.is_closed:
            env.close()


class NonFiniteLossError(RuntimeError):
    """A loss term became NaN or infinite."""


def check_finite(metrics, *, update: int, last_checkpoint: Path | str | None = None) -> None:
    """Raise :class:`NonFiniteLossError` naming the first non-finite ``loss_*`` term of ``metrics``."""
    for key, value in metrics.items():
        if isinstance(key, str) and key.startswith("loss_") and not torch.isfinite(value).all():
            kept = f"last good checkpoint: {last_checkpoint}" if last_checkpoint else "no checkpoint was written"
            raise NonFiniteLossError(f"non-finite loss term '{key}' ({value.detach().float().mean().item()}) at "
                                     f"update {update}; the weights are those before this update; {kept}")


class CheckedOptimizationStepper(DreamerV3OptimizationStepper):
    """TorchRL's :class:`~torchrl.trainers.algorithms.dreamer_v3.DreamerV3OptimizationStepper` that checks
    every ``loss_*`` term after the backward pass and *before* the optimizer step.

    A NaN or infinite term raises :class:`NonFiniteLossError` (naming the term, the update and
    ``last_checkpoint``) with the weights, the optimizer state and the target networks as they were
    before the update. The check reads the losses on the host once per update, on the eager path
    (``compile_train_step=False, cudagraph=False``, as the recipe runs it); inside a compiled step
    it is skipped.

    Keyword Args:
        as :class:`DreamerV3OptimizationStepper`.

    Attributes:
        updates (int): updates taken (set it when resuming); ``last_checkpoint`` (path or ``None``) is
            named in the error.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.updates = 0
        self.last_checkpoint = None

    def _forward_backward(self, sample: TensorDictBase) -> TensorDictBase:
        losses = super()._forward_backward(sample)
        if not torch.compiler.is_compiling():
            check_finite(losses, update=self.updates + 1, last_checkpoint=self.last_checkpoint)
        return losses

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        result = super().step(trainer, sub_batch)
        self.updates += 1
        return result
