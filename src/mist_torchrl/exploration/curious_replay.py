"""Curious Replay (Kauvar et al., 2023, https://arxiv.org/abs/2306.15934): world-model replay prioritised by
the world model's own loss, through TorchRL's ``PrioritizedSliceSampler``.

* :func:`prioritized_sequence_replay_buffer`: the ``[batch, seq_len]`` sequence buffer of
  :func:`mist_torchrl.training.replay.sequence_replay_buffer` (``[num_envs, time]`` storage, sequences never cross a
  trajectory) with TorchRL's :class:`~torchrl.data.replay_buffers.samplers.PrioritizedSliceSampler`: a
  sequence's start point is drawn with probability ``(p_i + eps)^alpha / sum_j (p_j + eps)^alpha``.
* :func:`sequence_model_loss`: DreamerV3's model loss per sequence (``[B]``: reconstruction summed over
  observation dims plus the posterior-prior KL summed over categoricals, both averaged over time), from the
  output of the ``DreamerV3ModelLoss`` forward.
* :class:`CuriousReplayAdapter`: :class:`~mist_torchrl.policies.adaptation.WorldModelAdapter` on that buffer; at
  each update every sampled sequence's start point gets Curious Replay's weight
  ``c * beta^visits + (loss + eps)^alpha`` (``update_priority``); data not replayed yet has weight ``c``.
  The defaults ``c = 1e4, beta = 0.7, alpha = 0.7`` are the values recalled from the paper, not re-checked
  against it. The loss is not importance-weighted (sampler ``beta = 0``).

TorchRL's prioritised samplers keep their priorities in TorchRL's compiled segment trees (``torchrl._torchrl``).
That extension loads only with the torch its wheel was built against (TorchRL 0.14.1: torch 2.14; with torch 2.13 it
fails on undefined symbols): :func:`prioritized_sequence_replay_buffer` checks it first and raises
:class:`SegmentTreesUnavailableError`, naming the fix, where it does not load.
"""

from __future__ import annotations

import importlib

import numpy as np
import torch
import torchrl
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import PrioritizedSliceSampler
from torchrl.data.replay_buffers.samplers import prioritized as _prioritized
from torchrl.modules.functional import symlog

from mist_torchrl.policies.adaptation import WorldModelAdapter
from mist_torchrl.training.replay import TRAJ_KEY

__all__ = ["CuriousReplayAdapter", "SegmentTreesUnavailableError", "SequencePrioritizedSampler",
           "prioritized_sequence_replay_buffer", "require_segment_trees", "sequence_model_loss"]

TORCH_FOR_TORCHRL = "2.14.1"
"""The torch release TorchRL's compiled extension loads with (the project's pin; see pyproject.toml)."""


class SegmentTreesUnavailableError(RuntimeError):
    """TorchRL's compiled segment trees (``torchrl._torchrl``) did not load, so no prioritised sampler works."""


def require_segment_trees() -> None:
    """Raise :class:`SegmentTreesUnavailableError` unless TorchRL's C++ segment trees loaded.

    TorchRL's ``PrioritizedSampler`` then fails only at construction with "SumSegmentTreeFp32 is not available";
    this names the cause (the import error of ``torchrl._torchrl``) and the fix."""
    if _prioritized.SumSegmentTreeFp32 is not None:
        return
    try:
        importlib.import_module("torchrl._torchrl")
        reason = "its segment trees are missing from it"
    except ImportError as err:
        reason = f"import torchrl._torchrl failed: {err}"
    raise SegmentTreesUnavailableError(
        f"TorchRL's prioritised replay needs its compiled extension torchrl._torchrl, which did not load with "
        f"torch {torch.__version__} and torchrl {torchrl.__version__} ({reason}). Install the torch it was built "
        f"against: pip install torch=={TORCH_FOR_TORCHRL} (then reinstall this project).")


class SequencePrioritizedSampler(PrioritizedSliceSampler):
    """TorchRL's ``PrioritizedSliceSampler`` with a fixed priority for data not replayed yet.

    Keyword Args:
        initial_priority (float, optional): the raw priority of data not replayed yet (``None``: TorchRL's
            default, the largest priority seen so far, 1 before any update). TorchRL's sampler has no such
            argument; Curious Replay needs it for its count bonus ``c`` on new data. Others: as the parent.
    """

    def __init__(self, *args, initial_priority: float | None = None, **kwargs):
        self.initial_priority = initial_priority
        super().__init__(*args, **kwargs)

    @property
    def default_priority(self):
        if self.initial_priority is None:
            return super().default_priority
        return self.initial_priority


def prioritized_sequence_replay_buffer(*, size: int, batch_size: int, seq_len: int, alpha: float = 0.7,
                                       beta: float = 0.0, eps: float = 1e-6, initial_priority: float | None = None,
                                       traj_key: NestedKey = TRAJ_KEY, device: str = "cpu") -> ReplayBuffer:
    """:func:`~mist_torchrl.training.replay.sequence_replay_buffer` with prioritised start points.

    Raises :class:`SegmentTreesUnavailableError` where TorchRL's compiled extension did not load.

    ``sample(return_info=True)`` gives ``(batch, info)``; ``info["index"]`` is the ``(row, time)`` index of
    the ``batch_size * seq_len`` steps, so ``start_index(info["index"], seq_len)`` names each sequence for
    ``buffer.update_priority(start, priority)``.

    Example:
        >>> rb = prioritized_sequence_replay_buffer(size=10_000, batch_size=4, seq_len=16)
        >>> rb.extend(collector_batch)            # [num_envs, time]
        >>> sample, info = rb.sample(return_info=True)
        >>> rb.update_priority(start_index(info["index"], 16), per_sequence_loss)
    """
    for name, value in (("size", size), ("batch_size", batch_size), ("seq_len", seq_len)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if not alpha >= 0 or not beta >= 0 or not eps > 0:
        raise ValueError(f"need alpha >= 0, beta >= 0, eps > 0; got {alpha!r}, {beta!r}, {eps!r}")
    require_segment_trees()
    sampler = SequencePrioritizedSampler(max_capacity=size, alpha=alpha, beta=beta, eps=eps, slice_len=seq_len,
                                         traj_key=traj_key, strict_length=True, initial_priority=initial_priority)
    return ReplayBuffer(storage=LazyTensorStorage(max_size=size, device=device, ndim=2), sampler=sampler,
                        batch_size=batch_size * seq_len, dim_extend=1)


def start_index(index, seq_len: int) -> torch.Tensor:
    """``[B, ndim]``: the storage index of each sequence's first step, from a sample's ``info["index"]``."""
    if isinstance(index, (tuple, list)):
        index = torch.stack([torch.as_tensor(i) for i in index], -1)
    index = torch.as_tensor(index)
    if index.ndim == 1:
        index = index.unsqueeze(-1)
    return index.reshape(-1, seq_len, index.shape[-1])[:, 0]


def sequence_model_loss(model_loss, out: TensorDictBase) -> torch.Tensor:
    """``[B]``: per sequence of ``out`` (``[B, T]``, the tensordict ``DreamerV3ModelLoss`` returns), the mean over
    time of the reconstruction error (squared, symlog'd as the loss does, summed over dims and heads) plus
    ``KL(posterior || prior)`` summed over categoricals. Free bits and loss weights are not applied."""
    tk = model_loss.tensor_keys
    obs_keys = tk.pixels if isinstance(tk.pixels, list) else [tk.pixels]
    reco_keys = tk.reco_pixels if isinstance(tk.reco_pixels, list) else [tk.reco_pixels]
    use_symlog = model_loss.reco_symlog
    use_symlog = [use_symlog] * len(obs_keys) if isinstance(use_symlog, bool) else list(use_symlog)
    b, t = out.shape[:2]
    total = torch.zeros(b, device=out.device)
    for obs_key, reco_key, sl in zip(obs_keys, reco_keys, use_symlog):
        target = out.get(("next", obs_key)).float()
        prediction = out.get(("next", reco_key)).float()
        if sl:
            target, prediction = symlog(target), symlog(prediction)
        error = (target - prediction).pow(2) if model_loss.reco_loss == "l2" else (target - prediction).abs()
        total = total + error.reshape(b, t, -1).sum(-1).mean(-1)
    post = torch.log_softmax(out.get(("next", tk.posterior_logits)).float(), -1)
    prior = torch.log_softmax(out.get(("next", tk.prior_logits)).float(), -1)
    kl = (post.exp() * (post - prior)).sum(-1).reshape(b, t, -1).sum(-1).mean(-1)
    return total + kl


class _PrioritizedSequences:
    """The adapter's buffer: ``sample()`` remembers each sequence's start point, ``set_priorities`` updates them
    with Curious Replay's priority ``c * beta^visits + (loss + eps)^alpha`` (what the sum tree holds)."""

    def __init__(self, buffer: ReplayBuffer, seq_len: int, *, count_bonus: float, count_decay: float):
        self.buffer, self.seq_len, self.starts = buffer, seq_len, None
        self.count_bonus, self.count_decay = float(count_bonus), float(count_decay)
        self.visits = np.zeros(buffer.sampler.max_size, dtype=np.int64)
        self.history: list[float] = []

    def extend(self, data: TensorDictBase) -> None:
        self.buffer.extend(data)

    def __len__(self) -> int:
        return len(self.buffer)

    def sample(self) -> TensorDictBase:
        sample, info = self.buffer.sample(return_info=True)
        self.starts = start_index(info["index"], self.seq_len)
        return sample

    def set_priorities(self, priority: torch.Tensor) -> None:
        if self.starts is None or self.starts.shape[0] != priority.shape[0]:
            raise RuntimeError("set_priorities needs the sequences of the last sample()")
        sampler, loss = self.buffer.sampler, priority.detach().double().cpu()
        flat = np.ravel_multi_index(tuple(self.starts.T.numpy()), tuple(self.buffer.storage.shape))
        np.add.at(self.visits, flat, 1)
        tree = self.count_bonus * self.count_decay ** torch.as_tensor(self.visits[flat], dtype=torch.float64)
        tree = tree + (loss + sampler._eps) ** sampler.alpha
        # the sampler stores (p + eps)^alpha: hand it the p whose image is the tree value above
        raw = tree ** (1.0 / sampler.alpha) - sampler._eps if sampler.alpha > 0 else torch.ones_like(tree)
        self.buffer.update_priority(self.starts, raw.float())
        self.history.append(float(priority.mean()))
        self.starts = None


class _PriorityFromModelLoss(nn.Module):
    """``DreamerV3ModelLoss`` as is, and the per-sequence loss of each call sent to the buffer as priority."""

    def __init__(self, model_loss, replay: _PrioritizedSequences):
        super().__init__()
        self.inner, self._replay = model_loss, [replay]  # a list: the buffer is no submodule

    def forward(self, sample: TensorDictBase):
        terms, out = self.inner(sample)
        with torch.no_grad():
            self._replay[0].set_priorities(sequence_model_loss(self.inner, out))
        return terms, out


class CuriousReplayAdapter(WorldModelAdapter):
    """:class:`~mist_torchrl.policies.adaptation.WorldModelAdapter` whose replay is prioritised by the world model's
    per-sequence loss (:func:`prioritized_sequence_replay_buffer`, :func:`sequence_model_loss`).

    Keyword Args:
        alpha, eps: the priority exponent and floor. count_bonus (``c``), count_decay (``beta``): Curious
            Replay's count term. Others: as ``WorldModelAdapter``.

    Every update's forward sets the sampling weight of each sampled sequence's start point to
    ``c * beta^visits + (loss + eps)^alpha`` (the loss under the weights before the step, the one being
    minimised; ``visits`` counts the times that start was replayed); data never replayed has weight ``c``.
    ``c = 0`` leaves loss-only prioritisation, new data then entering at the largest priority seen (TorchRL's
    default). ``priority_history`` keeps the mean
    sampled-sequence loss per update. The updates themselves are ``WorldModelAdapter.update``'s.
    """

    def __init__(self, parts, *, alpha: float = 0.7, eps: float = 1e-6, count_bonus: float = 1e4,
                 count_decay: float = 0.7, **kwargs):
        require_segment_trees()  # before the adapter builds anything
        super().__init__(parts, **kwargs)
        if not alpha > 0 or not count_bonus >= 0 or not 0 <= count_decay <= 1:
            raise ValueError(f"need alpha > 0, count_bonus >= 0, 0 <= count_decay <= 1; got {alpha!r}, "
                             f"{count_bonus!r}, {count_decay!r}")
        initial = count_bonus ** (1.0 / alpha) - eps if count_bonus > 0 else None
        buffer = prioritized_sequence_replay_buffer(size=kwargs.get("size", 100_000), batch_size=self.batch_size,
                                                    seq_len=self.seq_len, alpha=alpha, eps=eps,
                                                    initial_priority=initial)
        self.buffer = _PrioritizedSequences(buffer, self.seq_len, count_bonus=count_bonus, count_decay=count_decay)
        self.loss.model_loss = _PriorityFromModelLoss(self.loss.model_loss, self.buffer)

    @property
    def priority_history(self) -> list[float]:
        return self.buffer.history
