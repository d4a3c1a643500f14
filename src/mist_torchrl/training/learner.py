"""The DreamerV3 learner of a run: replayed ``[batch, seq_len]`` sequences, TorchRL's update-ratio schedule, and the
checked optimization step, with the MIST structure's training progress set before each update."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3UpdateRatio

from mist_torchrl.training.compile import compile_regions, compile_workarounds
from mist_torchrl.training.stepper import CheckedOptimizationStepper

__all__ = ["DreamerLearner"]


class DreamerLearner:
    """``learn(frames)``: the updates TorchRL's ``DreamerV3UpdateRatio`` pays for at ``frames`` env steps, each one
    :class:`~mist_torchrl.training.CheckedOptimizationStepper` step over a replayed ``[batch_size, seq_len]`` sample.

    Keyword Args:
        parts: the agent (:class:`~mist_torchrl.world_model.DreamerV3Parts`): its ``loss``, ``target_updater``,
            ``structure`` and ``sample_template``.
        optimizer: over ``parts.loss`` (:func:`~mist_torchrl.training.make_dreamer_optimizer`).
        replay_buffer: the sequence buffer (:func:`~mist_torchrl.training.sequence_replay_buffer`).
        batch_size, seq_len: the sample's shape.
        train_ratio: replayed steps per env step (DreamerV3's train ratio).
        total_frames: the run's env steps: the structure's schedules run on ``frames / total_frames``.
        compile: ``True`` compiles the whole step (the stepper's ``compile_train_step``, at the first sample);
            a :data:`~mist_torchrl.training.REGIONAL_COMPILE` mode compiles those parts; ``False`` nothing.
        device: where updates run.
    """

    def __init__(self, *, parts, optimizer: torch.optim.Optimizer, replay_buffer: ReplayBuffer, batch_size: int,
                 seq_len: int, train_ratio: float, total_frames: int, compile=False,
                 device: torch.device | str = "cpu"):
        if not train_ratio > 0:
            raise ValueError(f"train_ratio={train_ratio!r} must be > 0")
        if not (isinstance(total_frames, int) and total_frames >= 1):
            raise ValueError(f"total_frames={total_frames!r} must be an integer >= 1")
        self.parts, self.replay_buffer = parts, replay_buffer
        self.batch_size, self.seq_len, self.total_frames = batch_size, seq_len, total_frames
        self.device = torch.device(device)
        whole_step = compile is True
        self.stepper = CheckedOptimizationStepper(parts.loss, optimizer, parts.target_updater,
                                                  compile_train_step=whole_step, cudagraph=False)
        if whole_step:
            compile_workarounds()
        else:  # networks / world_model / losses: parts compiled on their own, the step eager (False: nothing)
            compile_regions(compile, parts.loss)
        self._warmed = not whole_step
        self.schedule = DreamerV3UpdateRatio(train_ratio / (batch_size * seq_len))

    @property
    def updates(self) -> int:
        return self.stepper.updates

    def learn_updates(self, updates: int, *, frames: int) -> TensorDictBase | None:
        """``updates`` learner steps at ``frames`` env steps; the mean of their scalar metrics (``None`` for none),
        summed on the device: the host reads them once per call, not once per update."""
        summed = None
        structure_loss = getattr(self.parts.loss, "structure_loss", None)
        B, T = self.batch_size, self.seq_len
        for _ in range(updates):
            if structure_loss is not None:
                structure_loss.set_progress(frames / self.total_frames)
            # Contiguous: a stored pixel frame keeps the env's channels-last strides, and a convolution over
            # strided input takes another kernel than over the same values contiguous (other float sums on
            # torch 2.14), so a run would depend on how its buffer stores frames. A no-op for contiguous data.
            sample = self.replay_buffer.sample().reshape(B, T).to(self.device).contiguous()
            sample.update(self.parts.sample_template(B, T, self.device))
            if not self._warmed:
                self.stepper.warmup(sample)  # a compiled step compiles once, on the first real sample's schema
                self._warmed = True
            out = self.stepper.step(None, sample)
            scalars = out.select(*(k for k, v in out.items()
                                   if isinstance(v, torch.Tensor) and v.numel() == 1 and v.is_floating_point()))
            summed = scalars.clone() if summed is None else summed.add_(scalars)
        return None if summed is None else summed / updates

    def learn(self, frames: int) -> TensorDictBase | None:
        """The updates the schedule pays for at ``frames`` env steps (:meth:`learn_updates`)."""
        return self.learn_updates(self.schedule(frames), frames=frames)

    def state_dict(self) -> dict:
        return {"loss": self.parts.loss.state_dict(), "stepper": self.stepper.state_dict(),
                "schedule": self.schedule.state_dict()}

    def load_state_dict(self, state: dict, *, updates: int, last_checkpoint=None) -> None:
        """Restore a checkpoint's learner; ``updates`` / ``last_checkpoint`` are named by a non-finite-loss error."""
        self.parts.loss.load_state_dict(state["loss"])
        self.stepper.load_state_dict(state["stepper"])
        self.schedule.load_state_dict(state["schedule"])
        self.stepper.updates, self.stepper.last_checkpoint = updates, last_checkpoint
