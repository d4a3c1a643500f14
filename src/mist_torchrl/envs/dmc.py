"""DeepMind Control Suite through TorchRL's ``DMControlWrapper`` (paper Section 5, Appendix E).

Tasks are named ``<domain>-<task>`` (``cheetah-run``, ``walker-walk``, ``reacher-hard``, any
other pair of ``dm_control.suite.ALL_TASKS``). Built as ``DMControlWrapper(suite.load(...),
from_pixels=..., render_kwargs=...)``: TorchRL 0.14.1's ``DMControlEnv(..., render_kwargs=...)``
passes ``render_kwargs`` on to the task constructor and fails.

Layout: states give ``"observation"`` (the suite's observation dict, concatenated in its own
key order); pixels give ``"pixels"`` (uint8 ``[3, H, W]``, rendered from ``camera_id``).
Both give ``"state_factors"``: the physics state ``qpos`` then ``qvel``, named
``qpos/<joint>`` and ``qvel/<joint>`` (``[k]`` suffixes for multi-dimensional joints).
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np
import torch
from torchrl.data import Bounded, Composite, Unbounded

from mist_torchrl import keys
from mist_torchrl.envs.common import (
    SimulatorGuard,
    SuiteInfo,
    check_task,
    fast_render_model,
    joint_coordinate_names,
    require,
)

__all__ = ["DMC_INSTRUCTIONS", "dmc_tasks", "make_dmc_worker"]

SUITE = "dmc"

#: Instruction text of the paper's DMControl tasks; other tasks get ``"<domain>: <task>"``.
DMC_INSTRUCTIONS = {
    "cheetah-run": "make the planar cheetah run forward as fast as possible",
    "walker-walk": "make the bipedal walker stand upright and walk forward",
    "walker-run": "make the bipedal walker stand upright and run forward",
    "reacher-easy": "move the two-link arm so that its fingertip reaches the large target",
    "reacher-hard": "move the two-link arm so that its fingertip reaches the small target",
    "cartpole-swingup": "swing the pole up and balance it by moving the cart",
    "cartpole-balance": "keep the pole balanced upright by moving the cart",
}


def dmc_tasks() -> list[str]:
    """Every ``<domain>-<task>`` name of ``dm_control.suite``."""
    suite = require("dm_control.suite", suite=SUITE, extra="dmc")
    return sorted(f"{d}-{t}" for d, t in suite.ALL_TASKS)


def _wrapper_class():
    require("dm_control", suite=SUITE, extra="dmc")
    from dm_control.rl.control import PhysicsError
    from torchrl.envs.libs.dm_control import DMControlWrapper

    from mist_torchrl.envs.common import SimulatorInstabilityError

    class DMControlSuiteEnv(SimulatorGuard, DMControlWrapper):
        """``DMControlWrapper`` with the project's layout and :class:`SimulatorGuard`.

        ``PhysicsError`` (dm_control's report of an invalid MuJoCo state) ends the episode.
        """

        guarded_errors = (PhysicsError, SimulatorInstabilityError)

        def _make_specs(self, env) -> None:
            super()._make_specs(env)
            physics = self._env.physics
            raw = self._env.observation_spec()
            spec = Composite(shape=self.batch_size, device=self.device)
            spec[keys.STATE_FACTORS] = Unbounded((physics.model.nq + physics.model.nv,), device=self.device)
            if self.from_pixels:
                h, w = raw["pixels"].shape[:2]
                spec[keys.PIXELS] = Bounded(0, 255, (3, h, w), dtype=torch.uint8, device=self.device)
            else:
                dim = sum(int(np.prod(s.shape)) for k, s in raw.items() if k != "pixels")
                spec[keys.OBSERVATION] = Unbounded((dim,), device=self.device)
            spec[keys.SIM_ERROR] = self.observation_spec[keys.SIM_ERROR]
            self.observation_spec = spec

        def _layout(self, observation: OrderedDict) -> dict:
            physics = self._env.physics
            out = {keys.STATE_FACTORS: np.concatenate([physics.data.qpos, physics.data.qvel]).astype(np.float32)}
            if self.from_pixels:
                out[keys.PIXELS] = np.ascontiguousarray(observation["pixels"].transpose(2, 0, 1))
            else:
                out[keys.OBSERVATION] = np.concatenate(
                    [np.asarray(v, dtype=np.float32).reshape(-1) for k, v in observation.items() if k != "pixels"]
                )
            return out

        def _output_transform(self, timestep_tuple):
            observation, *rest = super()._output_transform(timestep_tuple)
            return (self._layout(observation), *rest)

    return DMControlSuiteEnv


def make_dmc_worker(
    task: str,
    *,
    from_pixels: bool = False,
    action_repeat: int = 2,
    width: int = 64,
    height: int = 64,
    camera: int | str = 0,
    fast_render: bool = True,
    seed: int = 0,
    device: str | torch.device = "cpu",
):
    """One DMControl env (a ``DMControlWrapper``) in the project's layout, and its :class:`SuiteInfo`.

    Args:
        task: ``<domain>-<task>``, e.g. ``"cheetah-run"``.

    Keyword Args:
        from_pixels: render ``"pixels"`` (``[3, height, width]`` uint8) instead of ``"observation"``.
        action_repeat: simulator steps per agent step (rewards summed). Default 2.
        width, height, camera: rendering (camera id or name).
        fast_render: no shadows, no multisampling (much faster on software EGL).
        seed: the task's random state.
        device: env device.
    """
    valid = dmc_tasks()
    check_task(SUITE, task, valid)
    from dm_control import suite

    domain, name = task.split("-", 1)
    env = suite.load(domain, name, task_kwargs={"random": seed})
    if from_pixels and fast_render:
        fast_render_model(env.physics.model)
    kwargs = {"from_pixels": from_pixels, "pixels_only": False, "frame_skip": action_repeat, "device": device}
    if from_pixels:
        kwargs["render_kwargs"] = {"width": width, "height": height, "camera_id": camera}
    wrapped = _wrapper_class()(env, **kwargs)
    qpos, qvel = joint_coordinate_names(env.physics.model.ptr)
    info = SuiteInfo(
        suite=SUITE,
        task=task,
        obs_key=keys.PIXELS if from_pixels else keys.OBSERVATION,
        factor_names=tuple(f"qpos/{n}" for n in qpos) + tuple(f"qvel/{n}" for n in qvel),
        episode_length=math.ceil(env._step_limit / action_repeat),
        instruction=DMC_INSTRUCTIONS.get(task, f"{domain.replace('_', ' ')}: {name.replace('_', ' ')}"),
    )
    return wrapped, info
