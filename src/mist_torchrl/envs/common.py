"""Pieces shared by the simulator suites (DMControl, Meta-World, RoboSuite, Franka Kitchen).

Every suite env is built the same way, so that the recipe and the probes see one layout:

* a raw simulator, adapted where needed by a small gymnasium layer (:class:`SuiteObservation`)
  that exposes a ``Dict`` observation ``{"observation" | "pixels", "state_factors"}`` and
  ``info["success"]``;
* a TorchRL wrapper (``DMControlWrapper`` or ``GymWrapper``) with :class:`SimulatorGuard`
  mixed in, so a simulator that raises mid-episode ends the episode instead of the run;
* TorchRL transforms; :func:`mist_torchrl.envs.make_env` batches the workers (``SerialEnv``
  or ``ParallelEnv``) and appends ``StepCounter`` and ``InitTracker``.

Tensordict layout of one step of every suite (``N`` envs)::

    "observation"     float32 [N, D]        states (absent from pixels)
    "pixels"          uint8   [N, 3, H, W]  pixels (absent from states)
    "state_factors"   float32 [N, F]        ground truth, names in ``SuiteInfo.factor_names``
    "success"         bool    [N, 1]        where the suite defines success
    "subtask_success" bool    [N, K]        Franka Kitchen sequences only
    "sim_error"       bool    [N, 1]        this step ended because the simulator failed
    "step_count", "is_init", "done", "terminated", "truncated", "reward"
"""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase

from mist_torchrl import keys

__all__ = [
    "MissingDependencyError",
    "SimulatorGuard",
    "SimulatorInstabilityError",
    "SuiteInfo",
    "SuiteObservation",
    "UnknownTaskError",
    "require",
]

log = logging.getLogger("mist_torchrl.envs")


class MissingDependencyError(ImportError):
    """An optional simulator package is not installed (the message names the extra)."""


class UnknownTaskError(ValueError):
    """A task name a suite does not know (the message lists the valid names)."""


class SimulatorInstabilityError(RuntimeError):
    """Raised by the adapters when MuJoCo reports an unstable simulation (``mjWARN_BADQPOS/QVEL/QACC``)."""


def require(module: str, *, suite: str, extra: str, quiet: bool = False):
    """Import ``module`` or raise :class:`MissingDependencyError` in one line naming the extra.

    ``quiet`` drops what the import prints to stderr: gymnasium-robotics prints a notice about
    its Adroit envs (unrelated to Franka Kitchen) and robosuite logs setup warnings on every
    import; robosuite's console log handler, created during the import, stays silenced.
    """
    try:
        if quiet:
            with contextlib.redirect_stderr(io.StringIO()):
                return importlib.import_module(module)
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingDependencyError(
            f"suite {suite!r} needs the optional dependency {module!r} ({err.name or module} not importable); "
            f"install it with: pip install 'mist-torchrl[{extra}]'"
        ) from None


def check_task(suite: str, task: str | None, valid: Sequence[str]) -> str:
    """Return ``task`` if valid, else raise :class:`UnknownTaskError` listing the valid names."""
    if task not in valid:
        raise UnknownTaskError(f"unknown {suite} task {task!r}; valid tasks: {', '.join(valid)}")
    return task


@dataclass(frozen=True)
class SuiteInfo:
    """What the recipe, the probes and the evaluation need to know about an env, whatever its suite.

    Attributes:
        suite: ``env=<suite>`` name.
        task: task name within the suite.
        obs_key: ``"observation"`` (states) or ``"pixels"`` (images).
        factor_names: names of the ``"state_factors"`` columns, in order.
        episode_length: agent steps per episode (after action repeat).
        instruction: the task instruction text (encoded into a descriptor by :mod:`mist_torchrl.text`).
        mist_factors: the true MIST set when known (the factored POMDP), else ``None``.
        reward_statistic: what the task needs a latent to hold, when known (the factored POMDP), else ``None``:
            terms ``(a, b)`` (the difference ``a - b`` of two factors) or ``(a, None)`` (factor ``a``), over
            ``factor_names`` (:func:`~mist_torchrl.envs.spec.reward_statistic`).
        success_keys: keys holding success flags (``"success"``, ``"subtask_success"``).
        subtasks: names of the subtasks, in order, for ``"subtask_success"``.
    """

    suite: str
    task: str
    obs_key: str
    factor_names: tuple[str, ...]
    episode_length: int
    instruction: str
    mist_factors: tuple[str, ...] | None = None
    reward_statistic: tuple[tuple[str, str | None], ...] | None = None
    success_keys: tuple[str, ...] = ()
    subtasks: tuple[str, ...] = field(default_factory=tuple)


def _mujoco_bad_acc_count(data) -> int:
    """How many times MuJoCo found a NaN / huge ``qpos``, ``qvel`` or ``qacc`` (it then resets ``data``)."""
    import mujoco

    w = mujoco.mjtWarning
    return sum(int(data.warning[k].number) for k in (w.mjWARN_BADQPOS, w.mjWARN_BADQVEL, w.mjWARN_BADQACC))


def joint_coordinate_names(model) -> tuple[list[str], list[str]]:
    """Names of each ``qpos`` and each ``qvel`` coordinate of a ``mujoco.MjModel``, from its joints.

    A joint with several coordinates (free, ball) gets ``name[k]`` suffixes.
    """
    import mujoco

    qpos, qvel = [f"qpos{k}" for k in range(model.nq)], [f"qvel{k}" for k in range(model.nv)]
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
        for names, start, stop in (
            (qpos, model.jnt_qposadr[j], model.jnt_qposadr[j + 1] if j + 1 < model.njnt else model.nq),
            (qvel, model.jnt_dofadr[j], model.jnt_dofadr[j + 1] if j + 1 < model.njnt else model.nv),
        ):
            for k in range(start, stop):
                names[k] = name if stop - start == 1 else f"{name}[{k - start}]"
    return qpos, qvel


def fast_render_model(model) -> None:
    """Render options that cost little realism and much time on software EGL: no shadows, no multisampling.

    Must run before the model's first render (the GL context reads them when it is created).
    """
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0


def gymnasium_frame(env, renderer) -> np.ndarray:
    """``env.render()`` with ``renderer``'s own GL context made current first (``renderer``: the gymnasium
    ``MujocoRenderer`` that ``env.render()`` draws with).

    Gymnasium's ``MujocoRenderer`` makes its context current only when it holds two viewers. With any other
    MuJoCo renderer in the process (another suite's env, dm_control, robosuite, a second Meta-World task), the
    frame is drawn into whichever context was made current last: a blank image, or a wrong one
    (``tests/test_suites.py -k another_renderer``).
    """
    if renderer.viewer is not None:  # before the first render there is none: creating it makes it current
        renderer.viewer.make_context_current()
    return env.render()


class SuiteObservation:
    """Gymnasium adapter: ``Dict`` observations with ground truth, pixels on request, success in ``info``.

    Wraps a gymnasium-style env (``reset(seed=...) -> (obs, info)``, ``step(a) -> 5-tuple``) whose
    MuJoCo ``data`` is reachable through ``data_fn``. Built by the suite modules, not by users.

    Args:
        env: the simulator env (gymnasium API).

    Keyword Args:
        obs_fn: ``(raw_obs) -> float vector``, the state observation.
        factors_fn: ``(raw_obs) -> float vector``, the ground-truth factors (read from the simulator).
        num_factors: length of ``factors_fn()``.
        success_fn: ``(info) -> bool`` or ``None`` (no success defined).
        subtask_fn: ``(info) -> bool vector`` or ``None``; with ``num_subtasks`` entries.
        render_fn: ``(raw_obs) -> uint8 [H, W, 3]`` image, or ``None`` for states.
        pixel_shape: ``(3, H, W)`` when ``render_fn`` is given.
        data_fn: ``() -> mujoco.MjData`` for the instability check, or ``None``.
    """

    def __init__(
        self,
        env,
        *,
        obs_fn: Callable,
        obs_dim: int,
        factors_fn: Callable[[object], np.ndarray],
        num_factors: int,
        success_fn: Callable[[dict], bool] | None = None,
        subtask_fn: Callable[[dict], np.ndarray] | None = None,
        num_subtasks: int = 0,
        render_fn: Callable[[object], np.ndarray] | None = None,
        pixel_shape: tuple[int, int, int] | None = None,
        data_fn: Callable | None = None,
    ):
        import gymnasium as gym

        self.env = env
        self._obs_fn, self._factors_fn, self._render_fn = obs_fn, factors_fn, render_fn
        self._success_fn, self._subtask_fn, self._data_fn = success_fn, subtask_fn, data_fn
        spaces = {keys.STATE_FACTORS: gym.spaces.Box(-np.inf, np.inf, (num_factors,), np.float32)}
        if render_fn is None:
            spaces[keys.OBSERVATION] = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        else:
            spaces[keys.PIXELS] = gym.spaces.Box(0, 255, pixel_shape, np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = env.action_space
        self.num_subtasks = num_subtasks
        self.has_success = success_fn is not None
        self.metadata = getattr(env, "metadata", {})
        self.render_mode = None
        self.spec = None
        self._bad_acc = 0

    # gymnasium.Env protocol (duck-typed: TorchRL's GymWrapper reads these)
    @property
    def unwrapped(self):
        return self

    @property
    def np_random(self):
        return getattr(self.env, "np_random", None)

    def _observe(self, raw) -> dict:
        out = {keys.STATE_FACTORS: np.asarray(self._factors_fn(raw), dtype=np.float32)}
        if self._render_fn is None:
            out[keys.OBSERVATION] = np.asarray(self._obs_fn(raw), dtype=np.float32)
        else:
            frame = np.asarray(self._render_fn(raw))
            out[keys.PIXELS] = np.ascontiguousarray(frame.transpose(2, 0, 1))
        return out

    def _info(self, info: dict) -> dict:
        info = dict(info)
        if self._success_fn is not None:
            info["success"] = np.array([bool(self._success_fn(info))])
        if self._subtask_fn is not None:
            info["subtask_success"] = np.asarray(self._subtask_fn(info), dtype=bool)
        return info

    def reset(self, *, seed: int | None = None, options=None):
        # ``options`` (gymnasium's reset options) reach the simulator env only when given: the suites' own
        # resets take none, the RoboSuite probing scene takes its interventions there.
        raw, info = self.env.reset(seed=seed) if options is None else self.env.reset(seed=seed, options=options)
        if self._data_fn is not None:
            self._bad_acc = _mujoco_bad_acc_count(self._data_fn())
        return self._observe(raw), self._info(info)

    def step(self, action):
        raw, reward, terminated, truncated, info = self.env.step(action)
        if self._data_fn is not None:
            count = _mujoco_bad_acc_count(self._data_fn())
            if count > self._bad_acc:
                self._bad_acc = count
                raise SimulatorInstabilityError("MuJoCo reported an unstable simulation (bad qpos/qvel/qacc)")
        return self._observe(raw), float(reward), bool(terminated), bool(truncated), self._info(info)

    def close(self):
        self.env.close()

    def render(self):
        return None


class SimulatorGuard:
    """Mixin for TorchRL's ``GymLikeEnv`` wrappers: a simulator exception ends the episode, not the run.

    When the wrapped simulator raises one of ``guarded_errors`` during a step, the step returns the
    last observation with ``reward = 0``, ``done = truncated = True`` and ``"sim_error" = True``;
    the collector (or ``rollout``) then resets the env as after any episode end. Each event is
    counted in :attr:`sim_errors` and logged as a warning on the ``mist_torchrl.envs`` logger.
    The recipe counts ``("next", "sim_error")`` in its batches and logs ``train/sim_errors``.

    Mix it in before the TorchRL wrapper (``class MyEnv(SimulatorGuard, GymWrapper)``) and set
    ``guarded_errors`` on the class. It also declares float32 action and reward specs, so that
    every suite has one dtype (dm_control declares float64).
    """

    guarded_errors: tuple[type[BaseException], ...] = (SimulatorInstabilityError,)

    @property
    def sim_errors(self) -> int:
        return self.__dict__.get("_sim_errors", 0)

    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        # One dtype across suites (dm_control and some gym envs declare float64): the world model is float32.
        self.action_spec = self.action_spec.to(torch.float32)
        self.reward_spec = self.reward_spec.to(torch.float32)
        self.observation_spec[keys.SIM_ERROR] = Categorical(
            2, shape=(*self.batch_size, 1), dtype=torch.bool, device=self.device
        )

    def _remember(self, out: TensorDictBase) -> TensorDictBase:
        out.set(keys.SIM_ERROR, torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=out.device))
        self.__dict__["_last_out"] = out
        return out

    def _reset(self, tensordict=None, **kwargs):
        return self._remember(super()._reset(tensordict, **kwargs))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        try:
            return self._remember(super()._step(tensordict))
        except self.guarded_errors as err:
            self.__dict__["_sim_errors"] = self.sim_errors + 1
            log.warning("simulator error in %s (event %d), episode truncated and reset: %s",
                        type(self).__name__, self.sim_errors, str(err).splitlines()[0] if str(err) else repr(err))
            out = self.__dict__["_last_out"].clone()
            true = torch.ones((*self.batch_size, 1), dtype=torch.bool, device=out.device)
            out.set("done", true)
            out.set("truncated", true.clone())
            out.set("terminated", torch.zeros_like(true))
            out.set(self.reward_key, torch.zeros(self.reward_spec.shape, dtype=self.reward_spec.dtype,
                                                 device=out.device))
            out.set(keys.SIM_ERROR, true.clone())
            return out


def gym_wrapper_class():
    """TorchRL's ``GymWrapper`` with :class:`SimulatorGuard` (built lazily: gymnasium is imported here)."""
    global _GYM_WRAPPER
    if _GYM_WRAPPER is None:
        from torchrl.envs.libs.gym import GymWrapper

        class GymSuiteEnv(SimulatorGuard, GymWrapper):
            """``GymWrapper`` over a :class:`SuiteObservation` adapter, guarded against simulator errors.

            Guards :class:`SimulatorInstabilityError` (MuJoCo's bad qpos / qvel / qacc warnings) and
            ``mujoco.FatalError``.
            """

            guarded_errors = (SimulatorInstabilityError, _mujoco_fatal_error())

        _GYM_WRAPPER = GymSuiteEnv
    return _GYM_WRAPPER


_GYM_WRAPPER = None


def _mujoco_fatal_error() -> type[BaseException]:
    import mujoco

    return mujoco.FatalError


def wrap_adapter(adapter: SuiteObservation, *, action_repeat: int, device) -> EnvBase:
    """A guarded TorchRL ``GymWrapper`` over ``adapter``, reading ``success`` (and ``subtask_success``) from info."""
    from torchrl.envs.gym_like import default_info_dict_reader

    env = gym_wrapper_class()(adapter, frame_skip=action_repeat, device=device)
    info_specs = {}
    if adapter.has_success:
        info_specs[keys.SUCCESS] = Categorical(2, shape=(1,), dtype=torch.bool)
    if adapter.num_subtasks:
        info_specs[keys.SUBTASK_SUCCESS] = Categorical(2, shape=(adapter.num_subtasks,), dtype=torch.bool)
    if info_specs:
        env.set_info_dict_reader(default_info_dict_reader(list(info_specs), spec=info_specs))
    return env
