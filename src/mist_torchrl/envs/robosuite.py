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
from tensordict import TensorDict

from mist_torchrl import keys
from mist_torchrl.envs.batched import BatchedAdapterEnv
from mist_torchrl.envs.common import SuiteInfo, SuiteObservation, check_task, require, wrap_adapter

__all__ = [
    "PROBE_CONTROLLABLE",
    "PROBE_FACTOR_NAMES",
    "PROBE_GROUPS",
    "PROBE_VARIANTS",
    "ROBOSUITE_ALIASES",
    "ROBOSUITE_TASKS",
    "ProbeSceneEnv",
    "canonical_robosuite_task",
    "factor_names",
    "make_robosuite_batched",
    "make_robosuite_worker",
    "probe_group_members",
    "variant_indices",
]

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


def _probe_scene_model(env) -> None:
    """Build the probing scene's MJCF model on ``env`` (a robosuite ``Lift``): the table, the three cubes
    (``env.cubes``; ``env.cube`` is the green one Lift's reward reads) and their placement sampler."""
    from robosuite.models.arenas import TableArena
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask
    from robosuite.utils.mjcf_utils import CustomMaterial
    from robosuite.utils.placement_samplers import UniformRandomSampler

    robot = env.robots[0].robot_model
    robot.set_base_xpos(robot.base_xpos_offset["table"](env.table_full_size[0]))
    arena = TableArena(table_full_size=env.table_full_size, table_friction=env.table_friction,
                       table_offset=env.table_offset)
    arena.set_origin([0, 0, 0])
    wood = CustomMaterial(texture="WoodRed", tex_name="redwood", mat_name="redwood_mat",
                          tex_attrib={"type": "cube"}, mat_attrib={"texrepeat": "1 1", "specular": "0.4"})
    green = CustomMaterial(texture="WoodGreen", tex_name="greenwood", mat_name="greenwood_mat",
                           tex_attrib={"type": "cube"}, mat_attrib={"texrepeat": "1 1", "specular": "0.4"})
    size = [0.022, 0.022, 0.022]
    env.cubes = [
        BoxObject(name="cube0", size=size, rgba=[0, 1, 0, 1], material=green, rng=env.rng),
        BoxObject(name="cube1", size=size, rgba=[1, 0, 0, 1], material=wood, rng=env.rng),
        BoxObject(name="cube2", size=size, rgba=[1, 0, 0, 1], material=wood, rng=env.rng),
    ]
    env.cube = env.cubes[0]  # Lift's reward and success read self.cube
    env.placement_initializer = UniformRandomSampler(
        name="ProbeSampler", mujoco_objects=env.cubes, x_range=[-0.12, 0.12], y_range=[-0.12, 0.12],
        rotation=0.0, ensure_object_boundary_in_range=False, ensure_valid_placement=True,
        reference_pos=env.table_offset, z_offset=0.01, rng=env.rng,
    )
    env.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=env.cubes)


def _add_cube_observables(env, observables: dict) -> None:
    """Position and (x, y, z, w) quaternion sensors of ``cube1`` and ``cube2`` (Lift observes ``cube0``)."""
    from robosuite.utils.observables import Observable, sensor

    for i in (1, 2):
        body = env.cube_body_ids[i]

        @sensor(modality="object")
        def pos(obs_cache, body=body):
            return np.array(env.sim.data.body_xpos[body])

        @sensor(modality="object")
        def quat(obs_cache, body=body):
            return np.array(env.sim.data.body_xquat[body])[[1, 2, 3, 0]]

        for name, fn in ((f"cube{i}_pos", pos), (f"cube{i}_quat", quat)):
            fn.__name__ = name
            observables[name] = Observable(name=name, sensor=fn, sampling_rate=env.control_freq)


def _apply_probe_variant(env) -> None:
    """At a reset: restore every cube's baseline, then give two cubes this episode's variant (the pending
    intervention, else ``env.probe_variant`` or a random one, on two random cubes)."""
    model = env.sim.model
    for i, body in enumerate(env.cube_body_ids):
        model.body_mass[body] = env.base_mass[i]
        model.geom_friction[env.cube_geom_ids[i], 0] = env.base_friction[i]
    forced, env.next_intervention = env.next_intervention, None
    if forced is not None:  # an intervention: this variant, every cube but ``kept`` takes it
        index, kept = forced
        varied = tuple(i for i in range(3) if i != kept)
    else:
        index = (env.probe_variant if env.probe_variant is not None
                 else int(env.rng.integers(len(PROBE_VARIANTS))))
        varied = tuple(sorted(env.rng.choice(3, size=2, replace=False).tolist()))
    factor, value = PROBE_VARIANTS[index]
    for i in varied:
        cube = env.cubes[i]
        if factor == "mass":
            model.body_mass[env.cube_body_ids[i]] = env.base_mass[i] * value
        elif factor == "friction":
            model.geom_friction[env.cube_geom_ids[i], 0] = env.base_friction[i] * value
        else:
            qpos = env.sim.data.get_joint_qpos(cube.joints[0]).copy()
            qpos[3:7] = _quat_mul(_quat_about(factor, value), qpos[3:7])
            env.sim.data.set_joint_qpos(cube.joints[0], qpos)
    env.episode_variant, env.varied_cubes = index, varied


def probe_env_class():
    """The probing scene as a robosuite environment (registered as ``"MistProbeCubes"`` on first use)."""
    global _PROBE_CLASS
    if _PROBE_CLASS is not None:
        return _PROBE_CLASS
    from robosuite.environments.manipulation.lift import Lift
    from robosuite.environments.manipulation.manipulation_env import ManipulationEnv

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
            self.next_intervention = None  # (variant, kept cube) for the next reset only (set_next_intervention)
            self.episode_variant = None
            self.varied_cubes = ()
            self.base_mass = self.base_friction = None
            super().__init__(*args, **kwargs)

        def _load_model(self):
            ManipulationEnv._load_model(self)
            _probe_scene_model(self)

        def set_next_intervention(self, variant: int, kept_cube: int) -> None:
            """Fix the next reset's variant (index into :data:`PROBE_VARIANTS`) and the cube that keeps the
            baseline (0-2; the other two take the variant); later resets draw again."""
            if not 0 <= variant < len(PROBE_VARIANTS):
                raise ValueError(f"probe_variant must be in [0, {len(PROBE_VARIANTS) - 1}], got {variant}")
            if not 0 <= kept_cube < 3:
                raise ValueError(f"kept_cube must be 0, 1 or 2, got {kept_cube}")
            self.next_intervention = (int(variant), int(kept_cube))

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
                _add_cube_observables(self, observables)
            return observables

        def _reset_internal(self):
            super()._reset_internal()
            _apply_probe_variant(self)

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

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``options``: the probing scene's intervention for this reset, ``{"probe_variant": i, "kept_cube": c}``."""
        if seed is not None:
            # Re-seed in place: the placement samplers hold references to this generator.
            self.env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        if options is not None:
            if not hasattr(self.env, "set_next_intervention"):
                raise ValueError(f"reset options (interventions) are for the probing scene only, not "
                                 f"{type(self.env).__name__}")
            unknown = set(options) - {"probe_variant", "kept_cube"}
            if unknown:
                raise ValueError(f"unknown reset option(s) {sorted(unknown)}; valid: kept_cube, probe_variant")
            self.env.set_next_intervention(int(options["probe_variant"]), int(options["kept_cube"]))
        return self.env.reset(), {}

    def step(self, action):
        obs, reward, done, info = self.env.step(np.asarray(action, dtype=np.float64))
        return obs, reward, False, bool(done), info

    def close(self):
        # The viewer only: robosuite's own close frees the simulator, and a TorchRL env that a collector has
        # shut down must reset again (the batched path reuses its simulators); the sim goes with the object.
        self.env._destroy_viewer()

    def free(self):
        """robosuite's own close: viewer and simulator freed for good (the env cannot reset after it)."""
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


_OBJECT_FACTORS = ("x", "y", "z", "qw", "qx", "qy", "qz", "mass", "friction", "size_x", "size_y", "size_z")
_GRIPPER_FACTORS = ("eef_x", "eef_y", "eef_z", "eef_qw", "eef_qx", "eef_qy", "eef_qz", "gripper_open")


def factor_names(objects) -> tuple[str, ...]:
    """``"state_factors"`` names for the objects named ``objects`` (in order), then the gripper's."""
    return tuple(f"{o}_{c}" for o in objects for c in _OBJECT_FACTORS) + _GRIPPER_FACTORS


#: The probing scene's ``"state_factors"`` names (what :func:`make_robosuite_worker` gives for ``probe``).
PROBE_FACTOR_NAMES = factor_names(["cube0", "cube1", "cube2"])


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
    names = list(factor_names([prefix for prefix, _, _ in objects]))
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


#: The probing scene's factors an action reaches directly: the gripper's position and opening.
PROBE_CONTROLLABLE = ("eef_x", "eef_y", "eef_z", "gripper_open")

#: The paper's probing-table columns (tab:representation) over the probing scene's ``state_factors``:
#: (column, factor-name suffixes, object prefix); ``C-friction`` is this scene's own (friction variants).
PROBE_GROUPS = (
    ("Size", ("size_x", "size_y", "size_z"), "cube"),
    ("C-pos", ("x", "y", "z"), "cube"),
    ("C-orient", ("qw", "qx", "qy", "qz"), "cube"),
    ("G-pos", ("eef_x", "eef_y", "eef_z"), None),
    ("G-orient", ("eef_qw", "eef_qx", "eef_qy", "eef_qz"), None),
    ("G-openness", ("gripper_open",), None),
    ("C-mass", ("mass",), "cube"),
    ("C-friction", ("friction",), "cube"),
)


def probe_group_members(factor_names) -> dict[str, list[str]]:
    """The factors of each :data:`PROBE_GROUPS` column among ``factor_names`` (the probing scene's)."""
    out = {}
    for column, suffixes, prefix in PROBE_GROUPS:
        if prefix is None:
            out[column] = [n for n in suffixes if n in factor_names]
        else:
            out[column] = [n for n in factor_names if n.startswith(prefix) and n.split("_", 1)[1] in suffixes]
    return out


class ProbeSceneEnv(BatchedAdapterEnv):
    """The probing scene's simulators stepped together (``env.batched=true``), with interventions.

    ``reset(intervention=td)``: ``td["probe_variant"]`` (index into :data:`PROBE_VARIANTS`) and
    ``td["kept_cube"]`` (the cube that keeps the baseline), long ``[N]``, optionally ``td["mask"]`` (bool ``[N]``:
    the rows they apply to; the others draw as usual). :meth:`paired_intervention` makes the paired resets
    that segment separability reads: rows ``j`` and ``N / 2 + j`` share one (variant, kept cube).
    """

    def __init__(self, workers: list, *, device: str | torch.device = "cpu"):
        super().__init__(workers, device=device)
        self._options: list | None = None

    def _reset(self, tensordict=None, intervention=None, **kwargs):
        if intervention is None:
            return super()._reset(tensordict, **kwargs)
        n = self.batch_size[0]
        variant = intervention.get("probe_variant").reshape(n).tolist()
        kept = intervention.get("kept_cube").reshape(n).tolist()
        mask = intervention.get("mask", None)
        mask = [True] * n if mask is None else mask.reshape(n).tolist()
        self._options = [{"probe_variant": v, "kept_cube": k} if m else None for v, k, m in zip(variant, kept, mask)]
        try:
            return super()._reset(tensordict, **kwargs)
        finally:
            self._options = None

    def free(self) -> None:
        """Free every simulator for good (about 0.2 GB each); the env cannot reset after it. ``close`` keeps them,
        because a TorchRL collector's shutdown closes its env and the env may collect again."""
        for adapter in self._adapters:
            adapter.env.free()

    def _reset_one(self, i: int, views: dict, **kwargs) -> None:
        if self._options is not None and self._options[i] is not None:
            kwargs["options"] = self._options[i]
        super()._reset_one(i, views, **kwargs)

    def paired_intervention(self, num_envs: int, generator: torch.Generator | None = None,
                            factors=None) -> TensorDict:
        """A reset (``("intervention", ...)`` entries) giving rows ``j`` and ``V + j`` (``V = num_envs / 2``) the
        same (variant, kept cube): ``V`` distinct variants, each with a random kept cube (``V`` distinct pairs when
        ``V`` exceeds the variants). ``factors`` (``state_factors`` names; ``None``: all) restricts the variants to
        those that change one of them: ``*_mass`` the mass variants, ``*_friction`` the friction ones, the cube
        quaternions the rotations (visible from the first frame, where mass and friction show only on contact)."""
        if num_envs < 4 or num_envs % 2:
            raise ValueError(f"paired interventions need an even number of envs >= 4, got {num_envs}")
        pool = torch.tensor(variant_indices(factors))
        v = num_envs // 2
        if v > 3 * len(pool):
            raise ValueError(f"at most {6 * len(pool)} envs: {3 * len(pool)} (variant, kept cube) pairs")
        if v <= len(pool):  # distinct variants, each with a random kept cube
            variant = pool[torch.randperm(len(pool), generator=generator)[:v]]
            kept = torch.randint(3, (v,), generator=generator)
        else:
            pick = torch.randperm(3 * len(pool), generator=generator)[:v]
            variant, kept = pool[pick // 3], pick % 3
        return TensorDict({(keys.INTERVENTION, "probe_variant"): variant.repeat(2),
                           (keys.INTERVENTION, "kept_cube"): kept.repeat(2)}, [num_envs])


def variant_indices(factors=None) -> list[int]:
    """Indices of the :data:`PROBE_VARIANTS` that change one of ``factors`` (``state_factors`` names of the probing
    scene: ``*_mass``, ``*_friction``, or a cube quaternion ``*_qw`` .. ``*_qz`` for the rotations); ``None``: all.
    Raises ``ValueError`` when none of ``factors`` is changed by a variant."""
    if factors is None:
        return list(range(len(PROBE_VARIANTS)))
    kinds = set()
    for name in factors:
        if name.startswith("cube") and name.endswith("_mass"):
            kinds.add("mass")
        elif name.startswith("cube") and name.endswith("_friction"):
            kinds.add("friction")
        elif name.startswith("cube") and name.rsplit("_", 1)[-1] in ("qw", "qx", "qy", "qz"):
            kinds.update(("yaw", "roll", "pitch"))
    out = [i for i, (kind, _) in enumerate(PROBE_VARIANTS) if kind in kinds]
    if not out:
        raise ValueError(f"no probe variant changes any of {list(factors)}; variants change the cubes' mass, "
                         "friction and orientation (cube<i>_mass, cube<i>_friction, cube<i>_qw..qz)")
    return out


def make_robosuite_batched(task: str, *, num_envs: int, device: str | torch.device = "cpu", **options):
    """``num_envs`` RoboSuite workers (:func:`make_robosuite_worker`, ``options``) in one TorchRL env: a
    :class:`ProbeSceneEnv` for ``probe`` (interventions), a
    :class:`~mist_torchrl.envs.batched.BatchedAdapterEnv` otherwise; and the :class:`SuiteInfo`."""
    workers = [make_robosuite_worker(task, **options) for _ in range(num_envs)]
    cls = ProbeSceneEnv if canonical_robosuite_task(task) == "probe" else BatchedAdapterEnv
    return cls([w for w, _ in workers], device=device), workers[0][1]
