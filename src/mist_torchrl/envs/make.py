"""One entry point for every suite the recipe can train on."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, InitTracker, ParallelEnv, SerialEnv, StepCounter, TensorDictPrimer, TransformedEnv

from mist_torchrl import keys
from mist_torchrl.envs.common import SuiteInfo, require
from mist_torchrl.envs.factored import FactoredPOMDPEnv
from mist_torchrl.envs.spec import FactoredSpec, builtin_specs

__all__ = ["SUITES", "SUITE_EXTRAS", "add_recurrent_primer", "make_env", "suite_tasks"]

#: Suites the recipe knows, by ``env=<suite>`` name.
SUITES = ("factored", "dmc", "metaworld", "robosuite", "kitchen")
#: Suites with a ``batched=True`` path (one env stepping every simulator).
BATCHED_SUITES = ("dmc", "metaworld", "robosuite")
#: The package extra that installs each simulator suite.
SUITE_EXTRAS = {"dmc": "dmc", "metaworld": "metaworld", "robosuite": "robosuite", "kitchen": "kitchen"}


def _worker_factory(suite: str) -> Callable:
    if suite == "dmc":
        from mist_torchrl.envs.dmc import make_dmc_worker

        return make_dmc_worker
    if suite == "metaworld":
        from mist_torchrl.envs.metaworld import make_metaworld_worker

        return make_metaworld_worker
    if suite == "robosuite":
        from mist_torchrl.envs.robosuite import make_robosuite_worker

        return make_robosuite_worker
    from mist_torchrl.envs.kitchen import make_kitchen_worker

    return make_kitchen_worker


def canonical_task(suite: str, task):
    """The suite's own name for ``task``: robosuite accepts its env names (``Lift``, ``PickPlaceCan``,
    ``Stack``) case-insensitively next to the short ones; other suites' names are returned unchanged."""
    if suite == "robosuite":
        from mist_torchrl.envs.robosuite import canonical_robosuite_task

        return canonical_robosuite_task(task)
    return task


def suite_tasks(suite: str) -> list[str]:
    """Valid ``task`` names of a suite (raises :class:`MissingDependencyError` if its extra is missing)."""
    if suite not in SUITES:
        raise ValueError(f"unknown env suite {suite!r}; valid suites: {', '.join(SUITES)}")
    if suite == "factored":
        return sorted(builtin_specs())
    if suite == "dmc":
        from mist_torchrl.envs.dmc import dmc_tasks

        return dmc_tasks()
    if suite == "metaworld":
        from mist_torchrl.envs.metaworld import metaworld_tasks

        return metaworld_tasks()
    if suite == "robosuite":
        from mist_torchrl.envs.robosuite import ROBOSUITE_TASKS

        require("robosuite", suite=suite, extra="robosuite", quiet=True)
        return list(ROBOSUITE_TASKS)
    from mist_torchrl.envs.kitchen import KITCHEN_TASKS

    require("gymnasium_robotics", suite=suite, extra="kitchen", quiet=True)
    return list(KITCHEN_TASKS)


class _WorkerCreator:
    """Builds one worker env of a suite; keeps the :class:`SuiteInfo` of the first one it builds.

    One creator for all workers, so TorchRL's batched env treats them as one task and builds a
    single metadata env (in this process) besides the workers. Picklable for ``ParallelEnv``.
    """

    def __init__(self, factory: Callable, task: str | None, options: dict):
        self.factory, self.task, self.options = factory, task, options
        self.info: SuiteInfo | None = None

    def __call__(self) -> EnvBase:
        env, info = self.factory(self.task, **self.options)
        if self.info is None:
            self.info = info
        return env


def make_env(
    suite: str,
    *,
    task: str | None = None,
    spec: str | Path | dict | FactoredSpec | None = None,
    num_envs: int = 1,
    device: str | torch.device = "cpu",
    seed: int = 0,
    from_pixels: bool = False,
    action_repeat: int | None = None,
    render: Mapping | None = None,
    max_episode_steps: int | None = None,
    parallel: bool = False,
    batched: bool = False,
    suite_kwargs: Mapping | None = None,
    transforms: list | tuple = (),
) -> TransformedEnv:
    """Build a batched env of a suite, with ``InitTracker`` (``"is_init"``) appended.

    The result carries a :class:`~mist_torchrl.envs.common.SuiteInfo` as ``env.suite_info``
    (observation key, factor names, episode length, instruction, success keys).

    Args:
        suite: one of :data:`SUITES`.
        task: task name within the suite (factored: a built-in spec name; see :func:`suite_tasks`).
        spec: factored only: a spec YAML path, dict or :class:`~mist_torchrl.envs.FactoredSpec` (e.g. one task of
            :func:`~mist_torchrl.envs.sequence_specs`); overrides ``task``.
        num_envs: batch size.
        device: env device.
        seed: seed of the env's per-episode randomness (worker ``i`` gets ``seed + i``).
        from_pixels: simulator suites: ``"pixels"`` (uint8 ``[3, H, W]``) instead of ``"observation"``.
        action_repeat: simulator suites: simulator steps per agent step (default: the suite's, dmc 2).
        render: simulator suites: ``{"width", "height", "camera", "fast"}`` (64, 64, suite default, True);
            ``fast`` turns shadows and multisampling off (3-6x faster dm_control pixels on software EGL).
        max_episode_steps: cap episodes (``StepCounter`` truncation) below the suite's own length.
        parallel: simulator suites: one process per env (``ParallelEnv``) instead of ``SerialEnv``.
        batched: dmc, metaworld and robosuite: one env that steps every simulator per call
            (:class:`~mist_torchrl.envs.dmc_batched.BatchedDMControlEnv`,
            :class:`~mist_torchrl.envs.batched.BatchedAdapterEnv`) instead of ``SerialEnv``; the same
            values for the same seeds, less TorchRL bookkeeping per env.
        suite_kwargs: extra keyword arguments of the suite's worker factory (e.g. robosuite's
            ``probe_variant``).
        transforms: more TorchRL transforms (e.g. :class:`DistractorTransform`), applied before
            ``InitTracker``.

    Raises:
        ValueError: unknown suite or task, naming the valid ones.
        MissingDependencyError: the suite's extra is not installed (names the extra).
    """
    if suite not in SUITES:
        raise ValueError(f"unknown env suite {suite!r}; valid suites: {', '.join(SUITES)}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    if suite == "factored":
        env, info = _make_factored(task, spec, num_envs=num_envs, device=device, seed=seed)
    else:
        factory = _worker_factory(suite)
        options = _worker_options(render, suite_kwargs, from_pixels=from_pixels, seed=seed,
                                  action_repeat=action_repeat)
        env, info = _make_simulator(suite, task, factory, options, num_envs=num_envs, device=device,
                                    parallel=parallel, batched=batched, max_episode_steps=max_episode_steps)
    for transform in transforms:
        env.append_transform(transform)
        extra = getattr(transform, "factor_names", None)  # e.g. DistractorTransform's processes
        if extra:
            info = SuiteInfo(**{**info.__dict__, "factor_names": info.factor_names + tuple(extra)})
    env.append_transform(InitTracker())
    env.suite_info = info
    env.set_seed(seed)
    return env


def _make_factored(task: str | None, spec: str | Path | dict | FactoredSpec | None, *, num_envs: int,
                   device: str | torch.device, seed: int) -> tuple[TransformedEnv, SuiteInfo]:
    """The built-in factored POMDP from a built-in ``task`` name or a ``spec`` (which overrides it)."""
    if spec is None:
        names = builtin_specs()
        if task not in names:
            raise ValueError(f"unknown factored task {task!r}; valid tasks: {', '.join(sorted(names))}")
        spec = task
    base: EnvBase = FactoredPOMDPEnv(spec, num_envs=num_envs, device=device, seed=seed)
    info = SuiteInfo(
        suite="factored",
        task=spec.name if isinstance(spec, FactoredSpec) else str(task if spec == task else spec),
        obs_key=base.obs_key,
        factor_names=tuple(base.factor_names),
        episode_length=base.spec_.episode_length,
        instruction="",
        mist_factors=tuple(base.mist_factors),
        reward_statistic=base.spec_.reward_statistic,
    )
    return TransformedEnv(base), info


def _worker_options(render: Mapping | None, suite_kwargs: Mapping | None, *, from_pixels: bool, seed: int,
                    action_repeat: int | None) -> dict:
    """Keyword arguments of a simulator suite's worker factory (render options checked)."""
    render = dict(render or {})
    unknown = set(render) - {"width", "height", "camera", "fast"}
    if unknown:
        raise ValueError(f"unknown render option(s) {sorted(unknown)}; valid: camera, fast, height, width")
    options = dict(suite_kwargs or {})
    options.update(from_pixels=from_pixels, device="cpu", seed=seed)
    if action_repeat is not None:
        options["action_repeat"] = action_repeat
    for key, name in (("width", "width"), ("height", "height"), ("fast", "fast_render"), ("camera", "camera")):
        if render.get(key) is not None:
            options[name] = render[key]
    return options


def _make_batched(suite: str, task: str | None, options: dict, factory: Callable, *, num_envs: int,
                  device: str | torch.device, parallel: bool) -> tuple[EnvBase, SuiteInfo]:
    """One env stepping every simulator of a :data:`BATCHED_SUITES` suite."""
    if suite not in BATCHED_SUITES:
        raise ValueError(f"batched=True is for suites {', '.join(BATCHED_SUITES)}, got {suite!r}")
    if parallel:
        raise ValueError("batched=True and parallel=True exclude each other: pick one")
    if suite == "dmc":
        from mist_torchrl.envs.dmc_batched import make_dmc_batched

        return make_dmc_batched(task, num_envs=num_envs, **{**options, "device": device})
    if suite == "robosuite":
        from mist_torchrl.envs.robosuite import make_robosuite_batched

        return make_robosuite_batched(canonical_task(suite, task), num_envs=num_envs, **{**options, "device": device})
    from mist_torchrl.envs.batched import BatchedAdapterEnv

    workers = [factory(canonical_task(suite, task), **options) for _ in range(num_envs)]
    return BatchedAdapterEnv([w for w, _ in workers], device=device), workers[0][1]


def _make_simulator(suite: str, task: str | None, factory: Callable, options: dict, *, num_envs: int,
                    device: str | torch.device, parallel: bool, batched: bool,
                    max_episode_steps: int | None) -> tuple[TransformedEnv, SuiteInfo]:
    """A simulator suite's batched env with ``StepCounter`` at the episode length (capped by
    ``max_episode_steps``)."""
    if batched:
        base, info = _make_batched(suite, task, options, factory, num_envs=num_envs, device=device, parallel=parallel)
    else:
        creator = _WorkerCreator(factory, canonical_task(suite, task), options)
        base = (ParallelEnv if parallel else SerialEnv)(num_envs, creator, device=device)
        info = creator.info  # the batched env built one worker in this process for its metadata
    env = TransformedEnv(base)
    length = info.episode_length
    if max_episode_steps is not None:
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        length = min(length, max_episode_steps)
        info = SuiteInfo(**{**info.__dict__, "episode_length": length})
    env.append_transform(StepCounter(max_steps=length))
    return env, info


def add_recurrent_primer(env: TransformedEnv, *, state_dim: int, belief_dim: int) -> TransformedEnv:
    """Append a zero-valued ``state`` / ``belief`` primer (reset to zero at every episode start)."""
    env.append_transform(
        TensorDictPrimer(
            {keys.STATE: Unbounded(state_dim), keys.BELIEF: Unbounded(belief_dim)},
            random=False,
            default_value=0.0,
            expand_specs=True,
        )
    )
    return env
