"""N gymnasium-adapter simulators (Meta-World) in one TorchRL env: one ``step`` call steps all of them.

:class:`BatchedAdapterEnv` is the ``env.batched=true`` path of ``env=metaworld``. Built from the
workers the default path would run (one guarded ``GymWrapper`` over a
:class:`~mist_torchrl.envs.common.SuiteObservation` per env), it takes their specs and their
adapters and does per env what those wrappers and ``SerialEnv`` do, with TorchRL's per-env
bookkeeping done once per batch: the same specs and, for the same seeds, the same values.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator
from torchrl.envs import EnvBase

from mist_torchrl import keys
from mist_torchrl.envs.common import SimulatorInstabilityError, _mujoco_fatal_error

__all__ = ["BatchedAdapterEnv", "BatchedSimulators"]

log = logging.getLogger("mist_torchrl.envs")


class BatchedSimulators(EnvBase):
    """The shared part of the batched simulator envs: ``self._sims`` (one simulator per env row) stepped in
    one call, with TorchRL's bookkeeping once per batch. A subclass gives ``_fresh`` (new output tensors and
    numpy views of them), ``_reset_one(i, views)`` and ``_step_one(i, action, views) -> (reward, terminated,
    truncated)``; a simulator error (``self._guarded``) ends that env's episode with its previous output,
    ``reward = 0``, ``done = truncated = sim_error = True``."""

    _sims: list
    _guarded: tuple
    _last: dict | None
    _sim_errors: int

    @property
    def sim_errors(self) -> int:
        """Simulator errors that ended an episode so far (as ``SimulatorGuard.sim_errors``, summed over envs)."""
        return self._sim_errors

    def _wrap(self, tensors: dict, flags: dict) -> TensorDictBase:
        tensors.update(flags)
        self._last = tensors  # CPU tensors, never written again: rows for partial resets and simulator errors
        # On the env's device: a tensordict without one costs a ``.to`` when TorchRL nests it under "next".
        return TensorDict(tensors, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.is_closed = False  # a reset reopens a closed env (see close)
        n = self.batch_size[0]
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        mask = np.ones(n, dtype=bool) if mask is None else mask.reshape(n).cpu().numpy()
        tensors, views = self._fresh()
        last = self._last
        for i in range(n):
            if mask[i]:
                self._reset_one(i, views)
            elif last is not None:
                for k, view in views.items():
                    view[i] = last[k][i].numpy()
        false = torch.zeros(n, 1, dtype=torch.bool)
        flags = {"done": false, "terminated": false.clone(), "truncated": false.clone(), keys.SIM_ERROR: false.clone()}
        if last is not None and not mask.all():
            flags[keys.SIM_ERROR] = torch.where(torch.from_numpy(mask).unsqueeze(-1), false, last[keys.SIM_ERROR])
        return self._wrap(tensors, flags)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.batch_size[0]
        action = tensordict.get(keys.ACTION).detach().to("cpu", torch.float32).numpy()
        tensors, views = self._fresh()
        reward = np.zeros((n, 1), dtype=np.float64)
        terminated = np.zeros((n, 1), dtype=bool)
        truncated = np.zeros((n, 1), dtype=bool)
        error = np.zeros((n, 1), dtype=bool)
        for i in range(n):
            try:
                reward[i], terminated[i], truncated[i] = self._step_one(i, action[i], views)
            except self._guarded as err:
                self._sim_errors += 1
                log.warning("simulator error in %s env %d (event %d), episode truncated and reset: %s",
                            type(self).__name__, i, self._sim_errors,
                            str(err).splitlines()[0] if str(err) else repr(err))
                for k, view in views.items():
                    view[i] = self._last[k][i].numpy()
                reward[i], terminated[i], truncated[i], error[i] = 0.0, False, True, True
        flags = {
            keys.REWARD: torch.from_numpy(reward.astype(np.float32)),
            "done": torch.from_numpy(terminated | truncated),
            "terminated": torch.from_numpy(terminated),
            "truncated": torch.from_numpy(truncated),
            keys.SIM_ERROR: torch.from_numpy(error),
        }
        return self._wrap(tensors, flags)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the simulators' resources (renderers); the env stays usable, as a ``SerialEnv`` restarts
        after ``close`` (a TorchRL collector's ``shutdown`` closes its env)."""
        for sim in self._sims:
            sim.close()
        super().close(raise_if_closed=raise_if_closed)


class BatchedAdapterEnv(BatchedSimulators):
    """``len(workers)`` gymnasium-adapter simulators stepped together; batch size ``[len(workers)]``.

    Per step and env, as the worker (``GymWrapper`` with :class:`~mist_torchrl.envs.common.SimulatorGuard`)
    would: the float32 action repeated ``frame_skip`` times, rewards summed (a Python float) and stored as
    float32, the loop broken when the episode ends; ``terminated`` / ``truncated`` from the adapter;
    ``"success"`` / ``"subtask_success"`` from its info; a simulator error ends that env's episode with
    its previous output, ``reward = 0``, ``done = truncated = sim_error = True``. Seeding follows
    ``SerialEnv.set_seed`` over ``GymWrapper``: env ``i`` is reset with the ``i``-th seed of TorchRL's chain.

    Args:
        workers: the default path's worker envs (built, never stepped); their adapters are taken over.
    """

    def __init__(self, workers: list, *, device: str | torch.device = "cpu"):
        if not workers:
            raise ValueError("BatchedAdapterEnv needs at least one worker")
        n = len(workers)
        super().__init__(device=device, batch_size=torch.Size([n]))
        first = workers[0]
        # The wrappers stay referenced: a collected TorchRL env closes its simulator (RoboSuite frees its sim).
        self._workers = list(workers)
        self._adapters = self._sims = [w._env for w in workers]
        self.frame_skip = first.wrapper_frame_skip
        self._guarded = (SimulatorInstabilityError, _mujoco_fatal_error())
        spec_keys = list(first.observation_spec.keys())
        self._info_keys = [k for k in (keys.SUCCESS, keys.SUBTASK_SUCCESS) if k in spec_keys]
        self.action_spec = first.action_spec.expand(n, *first.action_spec.shape).to(self.device)
        self.reward_spec = first.reward_spec.expand(n, *first.reward_spec.shape).to(self.device)
        self.done_spec = first.done_spec.expand(n, *first.done_spec.shape).to(self.device)
        self.observation_spec = first.observation_spec.expand(n, *first.observation_spec.shape).to(self.device)
        self._obs_keys = [k for k in spec_keys if k not in (keys.SIM_ERROR, *self._info_keys)]
        self._shapes = {k: first.observation_spec[k] for k in (*self._obs_keys, *self._info_keys)}
        self._last: dict | None = None
        self._sim_errors = 0

    def _fresh(self) -> tuple[dict, dict]:
        n = self.batch_size[0]
        tensors = {k: torch.zeros((n, *s.shape), dtype=s.dtype) for k, s in self._shapes.items()}
        return tensors, {k: v.numpy() for k, v in tensors.items()}

    def _write(self, i: int, obs: dict, info: dict, views: dict) -> None:
        for k in self._obs_keys:
            views[k][i] = obs[k]
        for k in self._info_keys:
            views[k][i] = info[k]

    def _reset_one(self, i: int, views: dict, **kwargs) -> None:
        obs, info = self._adapters[i].reset(**kwargs)
        self._write(i, obs, info, views)

    def _step_one(self, i: int, action, views: dict) -> tuple:
        adapter, total = self._adapters[i], 0
        for _ in range(self.frame_skip):
            obs, r, term, trunc, info = adapter.step(action)
            total = total + r
            if term or trunc:
                break
        self._write(i, obs, info, views)
        return total, term, trunc

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Reset env ``i`` with the ``i``-th seed of TorchRL's chain (``SerialEnv.set_seed`` over ``GymWrapper``,
        whose seeding is a reset); returns the next seed of the chain."""
        for adapter in self._adapters:
            if seed is not None:
                adapter.reset(seed=seed)
                if not static_seed:
                    seed = seed_generator(seed)
        self._last = None
        return seed

    def _set_seed(self, seed: int | None) -> None:
        raise NotImplementedError("BatchedAdapterEnv seeds through set_seed")
