"""RoboSuite 1.5 (Panda arm) through a small gymnasium adapter and TorchRL's ``GymWrapper``.

Tasks: ``lift`` (robosuite ``Lift``), ``pickplace`` (``PickPlace`` with one object, the can, as
robosuite's ``PickPlaceCan``), ``stack`` (``Stack``) and ``probe``: the paper's probing scene
(Appendix E "Environment Settings"), :class:`ProbeCubes` below. Operational-space control
(robosuite's default Panda controller), 20 Hz, shaped rewards, ``horizon`` steps per episode
(default 500), ``"success"`` from the task's own success check.

``"state_factors"`` (from the simulator), per object ``<o>``: ``<o>_x, <o>_y, <o>_z``,
``<o>_qw .. <o>_qz``, ``<o>_mass``, ``<o>_friction`` (sliding), ``<o>_size_x .. <o>_size_z``
(half extents); then the gripper: ``eef_x .. eef_z``, ``eef_qw .. eef_qz``, ``gripper_open``
(finger separation).

The probing scene: three cubes of one size, ``cube0`` green, ``cube1`` and ``cube2`` identical
in colour and texture (red wood); the reward is Lift's, for ``cube0`` ("lift the green cube").
A bank of ten variants (:data:`PROBE_VARIANTS`) each changes one physical factor, a mass or
friction multiplier or a rotation about one axis, while every other factor keeps its baseline.
At every reset a variant is drawn (or fixed by ``probe_variant``) and two of the three cubes,
drawn at random, take it; the third keeps the baseline. Mass, friction and orientation are in
``"state_factors"``, so probes can tell which cubes differ.
"""

from __future__ import annotations

import numpy as np
import torch

from mist_torchrl import keys
from mist_torchrl.envs.common import SuiteInfo, SuiteObservation, check_task, require, wrap_adapter

__all__ = ["PROBE_VARIANTS", "ROBOSUITE_ALIASES", "ROBOSUITE_TASKS", "canonical_robosuite_task", "make_robosuite_worker"]

SUITE = "robosuite"

#: task name -> (robosuite env name, extra make kwargs, instruction)
ROBOSUITE_TASKS = {
    "lift": ("Lift", {}, "lift the red cube off the table"),
    "pickplace": ("PickPlace", {"single_object_mode": 2, "object_type": "can"},
                  "pick up the can and place it in its bin"),
    "stack": ("Stack", {}, "stack the red cube on top of the green cube"),
    "probe": ("MistProbeCubes", {}, "lift the green cube"),
}

#: Accepted spellings (compared case-insensitively): the short names and robosuite's own env names.
ROBOSUITE_ALIASES = {"lift": "lift", "pickplace": "pickplace", "pickplacecan": "pickplace", "stack": "stack",
                     "probe": "probe", "mistprobecubes": "probe"}


def canonical_robosuite_task(task):
    """The short name of a robosuite task given either spelling (``"Lift"``, ``"PickPlaceCan"``, ``"stack"``);
    an unknown name is returned unchanged (and refused later, with the valid names)."""
    return ROBOSUITE_ALIASES.get(task.lower(), task) if isinstance(task, str) else task


#: The probing scene's variants: (factor, value). Mass and friction are multipliers of the
#: baseline; roll / pitch / yaw are rotations in degrees about the world x / y / z axis.
PROBE_VARIANTS = (
    ("mass", 0.25), ("mass", 4.0), ("mass", 10.0),
    ("friction", 0.1), ("friction", 0.4), ("friction", 2.5),
    ("yaw", 30.0), ("yaw", 60.0), ("roll", 45.0), ("pitch", 45.0),
)

_PROBE_CLASS = None


def _quat_about(axis: str, degrees: float) -> np.ndarray:
    half = np.deg2rad(degrees) / 2
    q = np.zeros(4)
    q[0] = np.cos(half)
    q[1 + "xyz".index({"roll": "x", "pitch": "y", "yaw": "z"}[axis])] = np.sin(half)
    return q


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def probe_env_class():
    """The probing scene as a robosuite environment (registered as ``"MistProbeCubes"`` on first use)."""
    global _PROBE_CLASS
    if _PROBE_CLASS is not None:
        return _PROBE_CLASS
    from robosuite.environments.manipulation.lift import Lift
    from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
    from robosuite.models.arenas import TableArena
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.mjcf_utils import CustomMaterial
    from robosuite.utils.observables import Observable, sensor
    from robosuite.utils.placement_samplers import UniformRandomSampler

    class MistProbeCubes(Lift):
        """Three cubes, two identical in look, one physical factor varied on two of them per episode.

        Args (besides robosuite ``Lift``'s):
            probe_variant: index into :data:`PROBE_VARIANTS`, or ``None`` to draw one per episode.
        """

        def __init__(self, *args, probe_variant: int | None = None, **kwargs):
            if probe_variant is not None and not 0 <= probe_variant < len(PROBE_VARIANTS):
                raise ValueError(f"probe_variant must be in [0, {len(PROBE_VARIANTS) - 1}] or None, "
                                 f"got {probe_variant}")
            self.probe_variant = probe_variant
            self.episode_variant = None
            self.varied_cubes = ()
            self.base_mass = self.base_friction = None
            super().__init__(*args, **kwargs)

        def _load_model(self):
            ManipulationEnv._load_model(self)
            robot = self.robots[0].robot_model
            robot.set_base_xpos(robot.base_xpos_offset["table"](self.table_full_size[0]))
            arena = TableArena(table_full_size=self.table_full_size, table_friction=self.table_friction,
                               table_offset=self.table_offset)
            arena.set_origin([0, 0, 0])
            wood = CustomMaterial(texture="WoodRed", tex_name="redwood", mat_name="redwood_mat",
                                  tex_attrib={"type": "cube"}, mat_attrib={"texrepeat": "1 1", "specular": "0.4"})
            green = CustomMaterial(texture="WoodGreen", tex_name="greenwood", mat_name="greenwood_mat",
                                   tex_attrib={"type": "cube"}, mat_attrib={"texrepeat": "1 1", "specular": "0.4"})
            size = [0.022, 0.022, 0.022]
            self.cubes = [
                BoxObject(name="cube0", size=size, rgba=[0, 1, 0, 1], material=green, rng=self.rng),
                BoxObject(name="cube1", size=size, rgba=[1, 0, 0, 1], material=wood, rng=self.rng),
                BoxObject(name="cube2", size=size, rgba=[1, 0, 0, 1], material=wood, rng=self.rng),
            ]
            self.cube = self.cubes[0]  # Lift's reward and success read self.cube
            self.placement_initializer = UniformRandomSampler(
                name="ProbeSampler", mujoco_objects=self.cubes, x_range=[-0.12, 0.12], y_range=[-0.12, 0.12],
                rotation=0.0, ensure_object_boundary_in_range=False, ensure_valid_placement=True,
                reference_pos=self.table_offset, z_offset=0.01, rng=self.rng,
            )
            self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=self.cubes)

        def _setup_references(self):
            super()._setup_references()
            model = self.sim.model
            self.cube_body_ids = [model.body_name2id(c.root_body) for c in self.cubes]
            self.cube_geom_ids = [[model.geom_name2id(g) for g in c.contact_geoms] for c in self.cubes]
            if getattr(self, "base_mass", None) is None:  # robosuite re-runs this at every reset
                self.base_mass = [float(model.body_mass[b]) for b in self.cube_body_ids]
                self.base_friction = [model.geom_friction[g, 0].copy() for g in self.cube_geom_ids]

        def _setup_observables(self):
            observables = super()._setup_observables()
            if self.use_object_obs:
                for i in (1, 2):
                    body = self.cube_body_ids[i]

                    @sensor(modality="object")
                    def pos(obs_cache, body=body):
                        return np.array(self.sim.data.body_xpos[body])

                    @sensor(modality="object")
                    def quat(obs_cache, body=body):
                        return np.array(self.sim.data.body_xquat[body])[[1, 2, 3, 0]]

                    for name, fn in ((f"cube{i}_pos", pos), (f"cube{i}_quat", quat)):
                        fn.__name__ = name
                        observables[name] = Observable(name=name, sensor=fn, sampling_rate=self.control_freq)
            return observables

        def _reset_internal(self):
            super()._reset_internal()
            model = self.sim.model
            for i, body in enumerate(self.cube_body_ids):
                model.body_mass[body] = self.base_mass[i]
                model.geom_friction[self.cube_geom_ids[i], 0] = self.base_friction[i]
            index = self.probe_variant if self.probe_variant is not None else int(self.rng.integers(len(PROBE_VARIANTS)))
            factor, value = PROBE_VARIANTS[index]
            varied = tuple(sorted(self.rng.choice(3, size=2, replace=False).tolist()))
            for i in varied:
                cube = self.cubes[i]
                if factor == "mass":
                    model.body_mass[self.cube_body_ids[i]] = self.base_mass[i] * value
                elif factor == "friction":
                    model.geom_friction[self.cube_geom_ids[i], 0] = self.base_friction[i] * value
                else:
                    qpos = self.sim.data.get_joint_qpos(cube.joints[0]).copy()
                    qpos[3:7] = _quat_mul(_quat_about(factor, value), qpos[3:7])
                    self.sim.data.set_joint_qpos(cube.joints[0], qpos)
            self.episode_variant, self.varied_cubes = index, varied

    _PROBE_CLASS = MistProbeCubes
    return MistProbeCubes


class _RobosuiteGym:
    """Gymnasium-style API over a robosuite env (``reset(seed=...)`` and five-tuple ``step``)."""

    def __init__(self, env):
        import gymnasium as gym

        self.env = env
        low, high = env.action_spec
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32))
        self.metadata = {}

    def reset(self, *, seed: int | None = None):
        if seed is not None:
            # Re-seed in place: the placement samplers hold references to this generator.
            self.env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        return self.env.reset(), {}

    def step(self, action):
        obs, reward, done, info = self.env.step(np.asarray(action, dtype=np.float64))
        return obs, reward, False, bool(done), info

    def close(self):
        self.env.close()


def _objects(env, task: str) -> list[tuple[str, object, int]]:
    """(name, robosuite object, body id) of the task's objects."""
    if task == "lift":
        return [("cube", env.cube, env.cube_body_id)]
    if task == "stack":
        return [("cubeA", env.cubeA, env.cubeA_body_id), ("cubeB", env.cubeB, env.cubeB_body_id)]
    if task == "pickplace":
        obj = env.objects[env.object_id]
        return [(obj.name.lower(), obj, env.obj_body_id[obj.name])]
    return [(f"cube{i}", c, b) for i, (c, b) in enumerate(zip(env.cubes, env.cube_body_ids))]


def make_robosuite_worker(
    task: str,
    *,
    from_pixels: bool = False,
    action_repeat: int = 1,
    width: int = 64,
    height: int = 64,
    camera: str = "agentview",
    fast_render: bool = True,
    horizon: int = 500,
    probe_variant: int | None = None,
    seed: int = 0,
    device: str | torch.device = "cpu",
):
    """One RoboSuite env (Panda; a guarded ``GymWrapper``) in the project's layout, and its :class:`SuiteInfo`.

    Args:
        task: one of :data:`ROBOSUITE_TASKS`.

    Keyword Args:
        from_pixels: ``"pixels"`` (uint8 ``[3, height, width]``) from ``camera`` instead of ``"observation"``.
        action_repeat: simulator (20 Hz control) steps per agent step. Default 1.
        fast_render: accepted for a uniform interface; robosuite creates its GL context before the
            model can be changed, so it has no effect here.
        horizon: control steps per episode.
        probe_variant: ``probe`` only: fix the variant (index into :data:`PROBE_VARIANTS`).
        seed: the env's random generator.
    """
    suite = require("robosuite", suite=SUITE, extra="robosuite", quiet=True)
    task = canonical_robosuite_task(task)
    check_task(SUITE, task, list(ROBOSUITE_TASKS))
    import logging

    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    name, extra, instruction = ROBOSUITE_TASKS[task]
    if task == "probe":
        probe_env_class()
        extra = {"probe_variant": probe_variant}
    elif probe_variant is not None:
        raise ValueError("probe_variant applies to the 'probe' task only")
    env = suite.make(
        name,
        robots="Panda",
        has_renderer=False,
        has_offscreen_renderer=from_pixels,
        use_camera_obs=from_pixels,
        camera_names=camera,
        camera_heights=height,
        camera_widths=width,
        reward_shaping=True,
        control_freq=20,
        horizon=horizon,
        hard_reset=False,
        seed=seed,
        **extra,
    )
    objects = _objects(env, task)
    names = []
    for prefix, _, _ in objects:
        names += [f"{prefix}_{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz", "mass", "friction",
                                            "size_x", "size_y", "size_z")]
    names += ["eef_x", "eef_y", "eef_z", "eef_qw", "eef_qx", "eef_qy", "eef_qz", "gripper_open"]
    model, data = env.sim.model, env.sim.data
    geoms = [[model.geom_name2id(g) for g in obj.contact_geoms] for _, obj, _ in objects]
    sizes = [np.asarray(obj.get_bounding_box_half_size(), dtype=np.float64) for _, obj, _ in objects]

    def factors(raw) -> np.ndarray:
        parts = []
        for (_, _, body), geom, size in zip(objects, geoms, sizes):
            parts += [data.body_xpos[body], data.body_xquat[body], [model.body_mass[body]],
                      [model.geom_friction[geom[0], 0]], size]
        eef_quat = np.asarray(raw["robot0_eef_quat"])[[3, 0, 1, 2]]  # robosuite: xyzw
        finger = np.asarray(raw["robot0_gripper_qpos"])
        parts += [raw["robot0_eef_pos"], eef_quat, [finger[0] - finger[-1]]]
        return np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1) for p in parts])

    first = env.reset()
    state_keys = [k for k in ("robot0_proprio-state", "object-state") if k in first]
    adapter = SuiteObservation(
        _RobosuiteGym(env),
        obs_fn=lambda raw: np.concatenate([raw[k] for k in state_keys]),
        obs_dim=sum(first[k].size for k in state_keys),
        factors_fn=factors,
        num_factors=len(names),
        success_fn=lambda info: env._check_success(),
        # robosuite images follow the OpenGL convention (bottom row first): flip rows.
        render_fn=(lambda raw: raw[f"{camera}_image"][::-1]) if from_pixels else None,
        pixel_shape=(3, height, width),
        data_fn=lambda: data._data,
    )
    info = SuiteInfo(
        suite=SUITE,
        task=task,
        obs_key=keys.PIXELS if from_pixels else keys.OBSERVATION,
        factor_names=tuple(names),
        episode_length=-(-horizon // action_repeat),
        instruction=instruction,
        success_keys=(keys.SUCCESS,),
    )
    return wrap_adapter(adapter, action_repeat=action_repeat, device=device), info
