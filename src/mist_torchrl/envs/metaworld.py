"""Meta-World v3 through gymnasium and TorchRL's ``GymWrapper`` (paper Section 5, Appendix E).

Tasks are Meta-World's names without the version suffix (``door-open``, ``drawer-close``, ...;
all 50 of ``metaworld.ALL_V3_ENVIRONMENTS``). Each env is ``gym.make("Meta-World/MT1",
env_name="<task>-v3")``: a new goal (object and target placement) at every reset, 500 steps per
episode, ``info["success"]`` reported as ``"success"``.

``"state_factors"`` are read from the simulator: the hand (tool centre point) position, the
gripper opening, the position and quaternion of each task object, the goal position
(``hand_x, ..., gripper, obj0_x, ..., obj0_qw, ..., goal_z``).

:data:`PAPER_TASKS` lists the paper's single-task set, compositional targets and unseen tasks.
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
    require,
    wrap_adapter,
)

__all__ = ["PAPER_TASKS", "make_metaworld_worker", "metaworld_tasks"]

SUITE = "metaworld"

#: The paper's Meta-World tasks by role (Section 5, Appendix E).
PAPER_TASKS = {
    "single": ("box-close", "lever-pull", "assembly", "bin-picking", "handle-pull", "door-unlock", "faucet-close",
               "drawer-open"),
    "compositional": ("door-open", "drawer-close"),
    "unseen": ("coffee-push", "sweep-into", "push-wall", "reach-wall", "plate-slide"),
}

_INSTRUCTIONS = {
    "box-close": "grasp the lid and place it on the box",
    "lever-pull": "pull the lever up",
    "assembly": "pick up the nut and place it onto the peg",
    "bin-picking": "grasp the puck in one bin and place it in the other bin",
    "handle-pull": "pull the handle up",
    "door-unlock": "turn the lock on the door to unlock it",
    "faucet-close": "rotate the faucet handle to close it",
    "drawer-open": "pull the drawer open",
    "door-open": "open the door by pulling its handle",
    "drawer-close": "push the drawer closed",
    "coffee-push": "push the mug under the coffee machine",
    "sweep-into": "sweep the puck into the hole",
    "push-wall": "push the puck past the wall to the goal",
    "reach-wall": "reach the goal position behind the wall",
    "plate-slide": "slide the plate into the cabinet",
}


def metaworld_tasks() -> list[str]:
    """All 50 Meta-World v3 task names (without ``-v3``)."""
    metaworld = require("metaworld", suite=SUITE, extra="metaworld")
    return sorted(name[: -len("-v3")] for name in metaworld.ALL_V3_ENVIRONMENTS)


def make_metaworld_worker(
    task: str,
    *,
    from_pixels: bool = False,
    action_repeat: int = 1,
    width: int = 64,
    height: int = 64,
    camera: str = "corner2",
    fast_render: bool = True,
    seed: int = 0,
    device: str | torch.device = "cpu",
):
    """One Meta-World env (a guarded ``GymWrapper``) in the project's layout, and its :class:`SuiteInfo`.

    Args:
        task: e.g. ``"door-open"`` (see :func:`metaworld_tasks`).

    Keyword Args:
        from_pixels: ``"pixels"`` (uint8 ``[3, height, width]``) from ``camera`` instead of ``"observation"``.
        action_repeat: simulator steps per agent step. Default 1 (500 agent steps per episode).
        fast_render: no shadows, no multisampling.
        seed: the goal sampler's and the env's seed.
    """
    check_task(SUITE, task, metaworld_tasks())
    import gymnasium as gym

    kwargs = {"render_mode": "rgb_array", "width": width, "height": height, "camera_name": camera} if from_pixels else {}
    env = gym.make("Meta-World/MT1", env_name=f"{task}-v3", seed=seed, disable_env_checker=True, **kwargs)
    sim = env.unwrapped
    if from_pixels and fast_render:
        fast_render_model(sim.model)
    num_objects = len(sim._get_pos_objects()) // 3
    names = ["hand_x", "hand_y", "hand_z", "gripper"]
    for i in range(num_objects):
        names += [f"obj{i}_{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    names += ["goal_x", "goal_y", "goal_z"]

    def factors(raw) -> np.ndarray:
        # Read without side effects (``_get_obs`` would advance the frame stack): Meta-World keeps the unclipped
        # hand / gripper / object vector it just built for the observation in ``_prev_obs`` (step and reset);
        # building it again costs about as much as the simulator step (scipy quaternions). After a simulator
        # exception the step returns an old observation, so the simulator is read then.
        current = sim._get_curr_obs_combined_no_goal() if sim._did_see_sim_exception else sim._prev_obs
        return np.concatenate([current[: 4 + 7 * num_objects], sim._target_pos])

    adapter = SuiteObservation(
        env,
        obs_fn=lambda raw: raw,
        obs_dim=int(np.prod(env.observation_space.shape)),
        factors_fn=factors,
        num_factors=len(names),
        success_fn=lambda info: info.get("success", 0.0) > 0,
        # Meta-World's corner cameras render upside down: flip rows.
        render_fn=(lambda raw: gymnasium_frame(env, sim.mujoco_renderer)[::-1]) if from_pixels else None,
        pixel_shape=(3, height, width),
        data_fn=lambda: sim.data,
    )
    info = SuiteInfo(
        suite=SUITE,
        task=task,
        obs_key=keys.PIXELS if from_pixels else keys.OBSERVATION,
        factor_names=tuple(names),
        episode_length=-(-sim.max_path_length // action_repeat),
        instruction=_INSTRUCTIONS.get(task, task.replace("-", " ")),
        success_keys=(keys.SUCCESS,),
    )
    return wrap_adapter(adapter, action_repeat=action_repeat, device=device), info
