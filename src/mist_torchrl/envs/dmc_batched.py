"""N DeepMind Control tasks in one TorchRL env: one ``step`` call steps every simulator.

:class:`BatchedDMControlEnv` is the ``env.batched=true`` path of ``env=dmc``. It gives the same
tensordict layout, specs and values as the default path (``SerialEnv`` over one
``DMControlWrapper`` per env, :func:`mist_torchrl.envs.dmc.make_dmc_worker`) for the same seeds,
with TorchRL's per-env work done once per batch: one action tensor to numpy, one tensor per key
(written row by row through a numpy view of a fresh tensor), one tensordict.

Why not EnvPool (``envpool``, TorchRL's ``MultiThreadedEnv``): its dm_control tasks give the
suite's observation but not the physics state (``state_factors``: ``qpos`` then ``qvel``; e.g.
cheetah's root ``x`` position and walker's joint angles are absent from the observation), they
seed episodes with their own generator (no run would match the default path's values), have no
``humanoid_CMU`` tasks and render no pixels.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torchrl._utils import seed_generator
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from mist_torchrl import keys
from mist_torchrl.envs.batched import BatchedSimulators
from mist_torchrl.envs.common import (
    SimulatorInstabilityError,
    SuiteInfo,
    check_task,
    fast_render_model,
    joint_coordinate_names,
    require,
)
from mist_torchrl.envs.dmc import DMC_INSTRUCTIONS, SUITE, dmc_tasks

__all__ = ["BatchedDMControlEnv", "make_dmc_batched"]



class BatchedDMControlEnv(BatchedSimulators):
    """``num_envs`` copies of one dm_control task, stepped together; batch size ``[num_envs]``.

    The simulators are stepped one after the other in this process (dm_control is Python above
    MuJoCo); what is shared is TorchRL's bookkeeping. Per step and env it does what
    ``DMControlWrapper`` (with the project's layout and :class:`~mist_torchrl.envs.common.SimulatorGuard`)
    does: the action (float32) repeated ``action_repeat`` times, rewards summed in float64 and
    stored as float32, the loop broken at the episode's last step (``truncated`` when its discount
    is 1, else ``terminated``); a ``PhysicsError`` ends that env's episode with the previous
    observation, ``reward = 0``, ``done = truncated = sim_error = True``. Seeding follows
    ``SerialEnv.set_seed``: env ``i`` gets the ``i``-th seed of TorchRL's seed chain, a fresh
    ``RandomState`` for its task and a reset. Partial resets (``"_reset"``) reset only the
    flagged simulators.

    Args:
        task: ``<domain>-<task>``, e.g. ``"cheetah-run"``.

    Keyword Args:
        num_envs: simulators in the batch.
        from_pixels: ``"pixels"`` (uint8 ``[3, height, width]``) instead of ``"observation"``.
        action_repeat: simulator steps per agent step. Default 2.
        width, height, camera: rendering (camera id or name).
        fast_render: no shadows, no multisampling.
        seed: the tasks' random state at construction (``set_seed`` replaces it).
        device: env device.

    Examples:
        >>> env = BatchedDMControlEnv("cheetah-run", num_envs=4)
        >>> env.rollout(3)["next", "state_factors"].shape
        torch.Size([4, 3, 18])
    """

    def __init__(
        self,
        task: str,
        *,
        num_envs: int,
        from_pixels: bool = False,
        action_repeat: int = 2,
        width: int = 64,
        height: int = 64,
        camera: int | str = 0,
        fast_render: bool = True,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ):
        check_task(SUITE, task, dmc_tasks())
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1:
            raise ValueError(f"action_repeat must be a positive integer, got {action_repeat!r}")
        suite = require("dm_control.suite", suite=SUITE, extra="dmc")
        from dm_control.rl.control import PhysicsError

        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        domain, name = task.split("-", 1)
        self.task, self.from_pixels, self.action_repeat = task, from_pixels, action_repeat
        self._render = {"width": width, "height": height, "camera_id": camera}
        self._guarded = (PhysicsError, SimulatorInstabilityError)
        self._envs = self._sims = []
        for _ in range(num_envs):
            env = suite.load(domain, name, task_kwargs={"random": seed})
            if from_pixels and fast_render:
                fast_render_model(env.physics.model)
            self._envs.append(env)
        first = self._envs[0]
        model = first.physics.model
        self._nq, self._nv = model.nq, model.nv
        self._obs_slices = []  # (key, start, stop) of each suite observation in "observation"
        start = 0
        for k, s in first.observation_spec().items():
            size = int(np.prod(s.shape))
            self._obs_slices.append((k, start, start + size))
            start += size
        self._obs_dim = start
        self._obs_key = keys.PIXELS if from_pixels else keys.OBSERVATION
        self._last: dict | None = None
        self._sim_errors = 0
        qpos, qvel = joint_coordinate_names(model.ptr)
        self.suite_info = SuiteInfo(
            suite=SUITE,
            task=task,
            obs_key=self._obs_key,
            factor_names=tuple(f"qpos/{n}" for n in qpos) + tuple(f"qvel/{n}" for n in qvel),
            episode_length=math.ceil(first._step_limit / action_repeat),
            instruction=DMC_INSTRUCTIONS.get(task, f"{domain.replace('_', ' ')}: {name.replace('_', ' ')}"),
        )
        self._make_specs(first, num_envs)

    @property
    def num_envs(self) -> int:
        return self.batch_size[0]

    def _make_specs(self, env, n: int) -> None:
        a = env.action_spec()
        low = torch.tensor(np.array(a.minimum), dtype=torch.float32).expand(n, *a.shape)
        high = torch.tensor(np.array(a.maximum), dtype=torch.float32).expand(n, *a.shape)
        self.action_spec = Bounded(low, high, (n, *a.shape), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded((n, 1), dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag.clone(), truncated=flag.clone(), terminated=flag.clone(),
                                   shape=(n,), device=self.device)
        spec = Composite(shape=(n,), device=self.device)
        spec[keys.STATE_FACTORS] = Unbounded((n, self._nq + self._nv), device=self.device)
        if self.from_pixels:
            h, w = self._render["height"], self._render["width"]
            spec[keys.PIXELS] = Bounded(0, 255, (n, 3, h, w), dtype=torch.uint8, device=self.device)
        else:
            spec[keys.OBSERVATION] = Unbounded((n, self._obs_dim), device=self.device)
        spec[keys.SIM_ERROR] = flag.clone()
        self.observation_spec = spec

    # ------------------------------------------------------------------ buffers
    def _fresh(self) -> tuple[dict, dict]:
        """New output tensors (the previous step's stay valid: TorchRL keeps them as the next root) and
        numpy views of them to write rows into."""
        n = self.num_envs
        tensors = {keys.STATE_FACTORS: torch.empty(n, self._nq + self._nv)}
        if self.from_pixels:
            tensors[keys.PIXELS] = torch.empty(n, 3, self._render["height"], self._render["width"], dtype=torch.uint8)
        else:
            tensors[keys.OBSERVATION] = torch.empty(n, self._obs_dim)
        return tensors, {k: v.numpy() for k, v in tensors.items()}

    def _write(self, i: int, env, observation, views: dict) -> None:
        physics = env.physics
        row = views[keys.STATE_FACTORS][i]
        row[: self._nq] = physics.data.qpos
        row[self._nq:] = physics.data.qvel
        if self.from_pixels:
            views[keys.PIXELS][i] = physics.render(**self._render).transpose(2, 0, 1)
        else:
            row = views[keys.OBSERVATION][i]
            for k, start, stop in self._obs_slices:
                row[start:stop] = np.asarray(observation[k]).reshape(-1)

    # ------------------------------------------------------------------ env api
    def _reset_one(self, i: int, views: dict) -> None:
        env = self._envs[i]
        self._write(i, env, env.reset().observation, views)

    def _step_one(self, i: int, action, views: dict) -> tuple:
        from dm_env import StepType

        env, total, terminated, truncated = self._envs[i], 0, False, False
        for _ in range(self.action_repeat):
            ts = env.step(action)
            if ts.reward is not None:
                total = total + ts.reward
            if ts.step_type == StepType.LAST:
                if np.isclose(ts.discount, 1):
                    truncated = True
                else:
                    terminated = True
                break
        self._write(i, env, ts.observation, views)
        return total, terminated, truncated

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seed env ``i`` with the ``i``-th seed of TorchRL's chain (as ``SerialEnv.set_seed`` seeds its
        workers) and reset it; returns the next seed of the chain."""
        for env in self._envs:
            if seed is not None:
                env.task._random = np.random.RandomState(seed)
                env.reset()  # as DMControlWrapper._set_seed does
                if not static_seed:
                    seed = seed_generator(seed)
        self._last = None
        return seed

    def _set_seed(self, seed: int | None) -> None:  # set_seed seeds each simulator itself
        raise NotImplementedError("BatchedDMControlEnv seeds through set_seed")


def make_dmc_batched(task: str, *, num_envs: int, **kwargs) -> tuple[BatchedDMControlEnv, SuiteInfo]:
    """A :class:`BatchedDMControlEnv` and its :class:`SuiteInfo` (``make_dmc_worker``'s keywords)."""
    env = BatchedDMControlEnv(task, num_envs=num_envs, **kwargs)
    return env, env.suite_info
