"""The replay buffer DreamerV3-style learners sample: ``[batch, seq_len]`` sequences of env rows."""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler
from torchrl.envs.transforms import Transform

from mist_torchrl import keys

__all__ = ["TRAJ_KEY", "SharedFrames", "replay_keys", "sequence_replay_buffer"]

TRAJ_KEY, FRAME_INDEX, FRAME_ENV = keys.TRAJ_KEY, keys.FRAME_INDEX, keys.FRAME_ENV


class SharedFrames(Transform):
    """Replay-buffer transform that stores each observation frame once, not as ``obs`` and ``("next", obs)``.

    A TorchRL collector batch repeats every frame: step ``t``'s ``("next", obs)`` is step ``t + 1``'s
    ``obs`` (``step_mdp``). On ``extend`` (the transform's inverse) this writes the frames of each env
    row in time order into a per-env ring, an episode's first observation (``"is_init"``) then each
    step's next one, and stores per step only ``"frame_index"`` (its observation's place in the ring;
    its next observation is the following frame) and ``"frame_env"``. On ``sample`` it puts ``obs`` and
    ``("next", obs)`` back, so a sampled batch is the one the buffer without it gives (same values,
    dtype, keys). Frames per env: the storage's steps plus one per episode start; the ring starts with
    ``2 * ceil(steps / episode_length) + 2`` spare frames and grows (copying the live frames) when more
    episodes than that are stored.

    For ``[num_envs, time]`` sequence buffers (``ndim=2`` storage, ``dim_extend=1``), as
    :func:`sequence_replay_buffer` builds them; the ring is saved with the buffer (``dumps``: the
    transform's ``state_dict``).

    Keyword Args:
        obs_key: the observation stored once (e.g. ``"pixels"``, uint8 frames).
        size: the buffer's ``max_size`` (steps over all env rows).
        episode_length: expected episode length (sizes the spare frames; default: the env row's length).
        memmap_dir: write the ring to a memory-mapped file in this folder instead of RAM.
    """

    def __init__(self, *, obs_key: NestedKey = keys.PIXELS, size: int, episode_length: int | None = None,
                 memmap_dir: str | Path | None = None):
        super().__init__(in_keys=[], out_keys=[])
        self.obs_key = obs_key
        self.next_key = ("next", *((obs_key,) if isinstance(obs_key, str) else obs_key))
        self.size, self.episode_length = size, episode_length
        self.memmap_dir = None if memmap_dir is None else Path(memmap_dir)
        self.frames: torch.Tensor | None = None  # [num_envs, capacity, *frame] ring per env
        self.written: torch.Tensor | None = None  # [num_envs] frames written so far (global per-env index)
        self.roots: torch.Tensor | None = None  # [num_envs, steps] frame index of each stored step (storage mirror)
        self.steps: torch.Tensor | None = None  # [num_envs] steps stored so far

    # ------------------------------------------------------------------ storage
    def _alloc(self, shape, dtype) -> torch.Tensor:
        if self.memmap_dir is None:
            return torch.zeros(shape, dtype=dtype)
        self.memmap_dir.mkdir(parents=True, exist_ok=True)
        path = self.memmap_dir / f"frames_{shape[1]}.memmap"
        return MemoryMappedTensor.empty(shape, dtype=dtype, filename=path, existsok=True)

    def _init(self, data: TensorDictBase) -> None:
        n = data.shape[0]
        rows = self.size // n
        spare = 2 * math.ceil(rows / (self.episode_length or rows)) + 2
        frame = data.get(self.obs_key)
        self.frames = self._alloc((n, rows + spare, *frame.shape[2:]), frame.dtype)
        self.written = torch.zeros(n, dtype=torch.long)
        self.roots = torch.zeros(n, rows, dtype=torch.long)
        self.steps = torch.zeros(n, dtype=torch.long)

    @property
    def capacity(self) -> int:
        return 0 if self.frames is None else self.frames.shape[1]

    def _grow(self, needed: int) -> None:
        """A larger ring holding every live frame at ``index % new_capacity``."""
        old, cap = self.frames, max(needed, 2 * self.capacity)
        new = self._alloc((old.shape[0], cap, *old.shape[2:]), old.dtype)
        for e in range(old.shape[0]):
            start = int(self.written[e]) - min(int(self.written[e]), self.capacity)
            idx = torch.arange(start, int(self.written[e]))
            new[e, idx % cap] = old[e, idx % self.capacity]
        self.frames = new

    # ------------------------------------------------------------------ replay-buffer hooks
    def _inv_call(self, data: TensorDictBase) -> TensorDictBase:
        if data.ndim != 2:
            raise ValueError(f"SharedFrames stores [num_envs, time] batches, got batch size {tuple(data.shape)}")
        if self.frames is None:
            self._init(data)
        n, t = data.shape
        if n != self.frames.shape[0]:
            raise ValueError(f"SharedFrames was filled from {self.frames.shape[0]} env rows, got {n}")
        obs, nxt = data.get(self.obs_key), data.get(self.next_key)
        init = data.get(keys.IS_INIT).reshape(n, t).clone()
        for e in range(n):  # a row continuing the last stored frame needs no new first frame
            last = self.frames[e, (int(self.written[e]) - 1) % self.capacity]
            init[e, 0] |= bool(self.written[e] == 0) or not torch.equal(obs[e, 0], last)
        k = init.long().cumsum(1)
        steps = torch.arange(t).expand(n, t)
        root = self.written.unsqueeze(1) + steps + k - 1  # frame index of each step's observation
        written = self.written + t + k[:, -1]
        rows = self.roots.shape[1]
        pos = (self.steps.unsqueeze(1) + steps) % rows
        self.roots.scatter_(1, pos, root)
        self.steps += t
        oldest = torch.where(self.steps >= rows, self.roots.gather(1, (self.steps % rows).unsqueeze(1)).squeeze(1),
                             self.roots[:, 0])
        needed = int((written - oldest).max())
        if needed > self.capacity:
            self._grow(needed)
        cap = self.capacity
        envs = torch.arange(n).unsqueeze(1).expand(n, t)
        self.frames[envs[init], root[init] % cap] = obs[init]
        self.frames[envs.reshape(-1), (root + 1).reshape(-1) % cap] = nxt.reshape(n * t, *nxt.shape[2:])
        self.written = written
        out = data.exclude(self.obs_key, self.next_key)
        out.set(FRAME_INDEX, root)
        out.set(FRAME_ENV, envs.clone())
        return out

    def forward(self, data: TensorDictBase) -> TensorDictBase:
        index, env = data.get(FRAME_INDEX), data.get(FRAME_ENV)
        out = data.exclude(FRAME_INDEX, FRAME_ENV)
        out.set(self.obs_key, self.frames[env, index % self.capacity])
        out.set(self.next_key, self.frames[env, (index + 1) % self.capacity])
        return out

    # ------------------------------------------------------------------ checkpoints (ReplayBuffer.dumps / loads)
    _STATE = ("frames", "written", "roots", "steps")

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        if self.frames is not None:
            for name in self._STATE:
                destination[prefix + name] = torch.as_tensor(getattr(self, name)).clone()

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):
        if prefix + "frames" not in state_dict:
            return
        frames = state_dict[prefix + "frames"]
        self.frames = self._alloc(tuple(frames.shape), frames.dtype)
        self.frames.copy_(frames)
        for name in self._STATE[1:]:
            setattr(self, name, state_dict[prefix + name].clone())


def sequence_replay_buffer(*, size: int, batch_size: int, seq_len: int, traj_key: NestedKey = TRAJ_KEY,
                           device: str = "cpu", shared_obs_key: NestedKey | None = None,
                           episode_length: int | None = None, memmap_dir: str | Path | None = None) -> ReplayBuffer:
    """Sequences of ``seq_len`` steps that never cross a trajectory (``SliceSampler``).

    The storage is ``[num_envs, time]`` (``ndim=2``, written along time, ``dim_extend=1``): each
    collector batch ``[num_envs, frames_per_batch / num_envs]`` continues every env's row, so a
    sequence can span collector batches and ``seq_len`` is bounded by the episode, not the batch.
    ``sample()`` returns ``batch_size * seq_len`` steps; ``.reshape(batch_size, seq_len)`` gives the
    sequences.

    ``shared_obs_key`` (e.g. ``"pixels"``) stores that observation once per step instead of as ``obs``
    and ``("next", obs)`` (:class:`SharedFrames`; samples unchanged). ``memmap_dir`` keeps the storage
    (and the frames) in memory-mapped files under that folder (``LazyMemmapStorage``) instead of RAM.

    Example:
        >>> rb = sequence_replay_buffer(size=10_000, batch_size=4, seq_len=16)
        >>> rb.extend(collector_batch)            # [num_envs, time] from a TorchRL collector
        >>> sample = rb.sample().reshape(4, 16)
    """
    for name, value in (("size", size), ("batch_size", batch_size), ("seq_len", seq_len)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if memmap_dir is None:
        storage = LazyTensorStorage(max_size=size, device=device, ndim=2)
    else:
        storage = LazyMemmapStorage(max_size=size, device=device, ndim=2, scratch_dir=Path(memmap_dir) / "storage")
    transform = None
    if shared_obs_key is not None:
        transform = SharedFrames(obs_key=shared_obs_key, size=size, episode_length=episode_length,
                                 memmap_dir=None if memmap_dir is None else Path(memmap_dir) / "frames")
    return ReplayBuffer(
        storage=storage,
        transform=transform,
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
