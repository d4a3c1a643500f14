"""The replay buffer DreamerV3-style learners sample: ``[batch, seq_len]`` sequences of env rows."""

from __future__ import annotations

from collections.abc import Iterable

from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler

from mist_torchrl import keys

__all__ = ["TRAJ_KEY", "replay_keys", "sequence_replay_buffer"]

TRAJ_KEY = ("collector", "traj_ids")


def sequence_replay_buffer(*, size: int, batch_size: int, seq_len: int, traj_key: NestedKey = TRAJ_KEY,
                           device: str = "cpu") -> ReplayBuffer:
    """Sequences of ``seq_len`` steps that never cross a trajectory (``SliceSampler``).

    The storage is ``[num_envs, time]`` (``ndim=2``, written along time, ``dim_extend=1``): each
    collector batch ``[num_envs, frames_per_batch / num_envs]`` continues every env's row, so a
    sequence can span collector batches and ``seq_len`` is bounded by the episode, not the batch.
    ``sample()`` returns ``batch_size * seq_len`` steps; ``.reshape(batch_size, seq_len)`` gives the
    sequences.

    Example:
        >>> rb = sequence_replay_buffer(size=10_000, batch_size=4, seq_len=16)
        >>> rb.extend(collector_batch)            # [num_envs, time] from a TorchRL collector
        >>> sample = rb.sample().reshape(4, 16)
    """
    for name, value in (("size", size), ("batch_size", batch_size), ("seq_len", seq_len)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    return ReplayBuffer(
        storage=LazyTensorStorage(max_size=size, device=device, ndim=2),
        sampler=SliceSampler(slice_len=seq_len, traj_key=traj_key, strict_length=True),
        batch_size=batch_size * seq_len,
        dim_extend=1,
    )


def replay_keys(loss, *, provided: Iterable[NestedKey] = (keys.STATE, keys.BELIEF),
                extra: Iterable[NestedKey] = (("next", keys.STATE_FACTORS), TRAJ_KEY)) -> list[NestedKey]:
    """The keys a transition must keep in the replay buffer for ``loss``: its ``in_keys`` less the
    ``provided`` ones (the recurrent state, which each sample starts from zero), plus ``extra``
    (the trajectory id the sampler needs; the true factors the probes read)."""
    provided = {_norm(k) for k in provided}
    out = [k for k in loss.in_keys if _norm(k) not in provided]
    out += [k for k in extra if _norm(k) not in {_norm(o) for o in out}]
    return out


def _norm(key: NestedKey) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)
