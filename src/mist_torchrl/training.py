"""Training-loop pieces that every recipe needs: a learner step that refuses non-finite losses, seeding,
env closing, result files."""

from __future__ import annotations

import contextlib
import json
import random
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3OptimizationStepper

__all__ = ["CheckedOptimizationStepper", "NonFiniteLossError", "check_finite", "closing_env", "compile_workarounds",
           "seed_everything", "write_json"]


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


def write_json(path: str | Path, payload: dict) -> None:
    """Write ``payload`` as indented JSON, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n")


def compile_workarounds() -> None:
    """What ``torch.compile`` of the DreamerV3 learner step needs on this torch (2.13), set for the process:

    - inductor's pattern matcher fails on the RSSM's slicing (``BackendCompilerFailed: Not all inputs to
      pattern found in match.kwargs ... slice_shape``): ``pattern_matcher = False``.
    - inductor's in-place buffer reuse (``inplace_buffers``) computes wrong world-model gradients. In the
      compiled backward, the encoder's and the posterior's MLP biases and norm weights come out as one
      buffer per pair (the two ``.grad`` tensors then share storage), and the posterior's other
      gradients are wrong too (relative error 1-2.5 against eager). The forward losses are right. Eager,
      ``aot_eager`` and ``aot_eager_decomp_partition`` give the eager gradients, and so does inductor with
      ``inplace_buffers = False``, so it is turned off (tests/test_recipe.py checks the compiled step
      against the eager one on the same batches)."""
    import torch._inductor.config as inductor_config

    inductor_config.pattern_matcher = False
    inductor_config.inplace_buffers = False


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
