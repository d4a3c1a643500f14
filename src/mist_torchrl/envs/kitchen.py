"""Franka Kitchen (gymnasium-robotics ``FrankaKitchen-v1``) through TorchRL's ``GymWrapper``.

Single tasks (paper Section 5): ``microwave``, ``kettle``, ``stove`` (bottom burner), ``light``
(light switch), ``cabinet`` (slide cabinet). Sequences (Appendix E, skill generalization):
``mt1`` = microwave -> kettle -> stove -> light and ``mt2`` = microwave -> stove -> light ->
slide cabinet. The simulator completes subtasks in any order and rewards each completion
once; ``"subtask_success"`` holds one flag per subtask (in the sequence's order, set once the
subtask was completed in this episode) and ``"success"`` is set when all are done (the
episode then terminates). 280 steps per episode.

``"state_factors"``: every joint coordinate of the scene (``qpos``: the arm's 9, then the
appliances' and the kettle's free joint), named after the model's joints.
"""

from __future__ import annotations

import numpy as np
import torch

from mist_torchrl import keys
from mist_torchrl.envs.common import (
    SuiteInfo,
    SuiteObservation,
    check_task,
    fast_render_model,
    gymnasium_frame,
    joint_coordinate_names,
    require,
    wrap_adapter,
)

__all__ = ["KITCHEN_TASKS", "make_kitchen_worker"]

SUITE = "kitchen"

#: task name -> (FrankaKitchen subtasks in order, instruction)
KITCHEN_TASKS = {
    "microwave": (("microwave",), "open the microwave door"),
    "kettle": (("kettle",), "move the kettle to the top left burner"),
    "stove": (("bottom burner",), "turn on the bottom burner of the stove"),
    "light": (("light switch",), "turn on the light switch"),
    "cabinet": (("slide cabinet",), "slide the cabinet door to the right"),
    "mt1": (("microwave", "kettle", "bottom burner", "light switch"),
            "open the microwave, then move the kettle, then turn on the stove, then turn on the light"),
    "mt2": (("microwave", "bottom burner", "light switch", "slide cabinet"),
            "open the microwave, then turn on the stove, then turn on the light, then slide the cabinet to the right"),
}


def make_kitchen_worker(
    task: str,
    *,
    from_pixels: bool = False,
    action_repeat: int = 1,
    width: int = 64,
    height: int = 64,
    camera: int | str | None = None,
    fast_render: bool = True,
    seed: int = 0,
    device: str | torch.device = "cpu",
):
    """One Franka Kitchen env (a guarded ``GymWrapper``) in the project's layout, and its :class:`SuiteInfo`.

    Args:
        task: one of :data:`KITCHEN_TASKS`.

    Keyword Args:
        from_pixels: ``"pixels"`` (uint8 ``[3, height, width]``) instead of ``"observation"``.
        action_repeat: simulator steps per agent step. Default 1.
        camera: a camera id or name of the model (default: the env's free camera).
        fast_render: no shadows, no multisampling.
        seed: the env's seed.
    """
    gym_robotics = require("gymnasium_robotics", suite=SUITE, extra="kitchen", quiet=True)
    check_task(SUITE, task, list(KITCHEN_TASKS))
    import gymnasium as gym

    gym.register_envs(gym_robotics)
    subtasks, instruction = KITCHEN_TASKS[task]
    kwargs = {}
    if from_pixels:
        kwargs = {"render_mode": "rgb_array", "width": width, "height": height}
        if isinstance(camera, str):
            kwargs["camera_name"] = camera
        elif camera is not None:
            kwargs["camera_id"] = camera
    env = gym.make("FrankaKitchen-v1", tasks_to_complete=list(subtasks), disable_env_checker=True, **kwargs)
    robot = env.unwrapped.robot_env
    if from_pixels and fast_render:
        fast_render_model(robot.model)
    qpos_names, _ = joint_coordinate_names(robot.model)
    names = [f"qpos/{n}" for n in qpos_names]

    def subtask_flags(info: dict) -> np.ndarray:
        done = set(info.get("episode_task_completions", ()))
        return np.array([t in done for t in subtasks])

    adapter = SuiteObservation(
        env,
        obs_fn=lambda raw: raw["observation"],
        obs_dim=int(np.prod(env.observation_space["observation"].shape)),
        factors_fn=lambda raw: robot.data.qpos.copy(),
        num_factors=len(names),
        success_fn=lambda info: bool(subtask_flags(info).all()),
        subtask_fn=subtask_flags if len(subtasks) > 1 else None,
        num_subtasks=len(subtasks) if len(subtasks) > 1 else 0,
        render_fn=(lambda raw: gymnasium_frame(env, robot.mujoco_renderer)) if from_pixels else None,
        pixel_shape=(3, height, width),
        data_fn=lambda: robot.data,
    )
    wrapped = wrap_adapter(adapter, action_repeat=action_repeat, device=device)
    info = SuiteInfo(
        suite=SUITE,
        task=task,
        obs_key=keys.PIXELS if from_pixels else keys.OBSERVATION,
        factor_names=tuple(names),
        episode_length=-(-env.spec.max_episode_steps // action_repeat),
        instruction=instruction,
        success_keys=(keys.SUCCESS, keys.SUBTASK_SUCCESS) if len(subtasks) > 1 else (keys.SUCCESS,),
        subtasks=tuple(subtasks) if len(subtasks) > 1 else (),
    )
    return wrapped, info
