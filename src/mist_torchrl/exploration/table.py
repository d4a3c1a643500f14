"""The probing table's run (paper Appendix "Full Results on Representation Probing", ``tab:representation``): for
each exploration method of :data:`~.phase.METHODS`, collect one env-step budget with it, measure what the data and
the explorer reached, train the same world model on that data and probe its posterior (:mod:`~.wm_probes`).

:func:`probing_table` is that loop, with explicit keyword arguments: the envs (a probe env, a coverage env and a
factory for each method's training env), factories for the world model and the explorers, and the sizes. It makes
each method's row independent of the methods before it (each starts from ``seed``, and every method is probed on
the same episodes), and it shares the first part of a skill library between that method's row and mist's.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torchrl.envs import EnvBase
from tqdm import tqdm

from mist_torchrl.evaluation.tables import probe_groups
from mist_torchrl.exploration._checks import check_choice, check_int
from mist_torchrl.exploration.collection import ExplorationData, collect, rollout_policy
from mist_torchrl.exploration.library import SKILL_LIBRARIES
from mist_torchrl.exploration.phase import METHODS, library_phase
from mist_torchrl.exploration.scoring import mist_probing
from mist_torchrl.exploration.wm_probes import (
    PROBE_INITS,
    coverage,
    probe_world_model,
    revealed_fraction,
    train_world_model,
)
from mist_torchrl.training.replay import replay_keys

__all__ = ["COVERAGE_SEED_OFFSET", "PROBE_SEED_OFFSET", "ProbingScene", "probing_table"]

PROBE_SEED_OFFSET = 10_000
"""The probe env's seed is ``seed + PROBE_SEED_OFFSET`` (re-seeded before every method's probe)."""
COVERAGE_SEED_OFFSET = 20_000
"""The coverage env's seed is ``seed + COVERAGE_SEED_OFFSET`` (re-seeded before every method's coverage)."""


@dataclass(frozen=True)
class ProbingScene:
    """What the probing table reads of the env it probes: a factored spec (``spec``), or the RoboSuite probing scene
    (``spec=None``; its interventions are the scene's variants, its hidden factors the cubes' mass and friction).

    Args:
        name: shown in the table's setup (``"factored/<spec>"``, ``"robosuite/probe"``).
        factor_names, hidden_factors, controllable: the scene's factors, its hidden ones, those an action reaches.
        episode_length: env steps of one episode.
        spec: the :class:`~mist_torchrl.envs.FactoredSpec`, or ``None`` for the RoboSuite scene.
    """

    name: str
    factor_names: tuple[str, ...]
    hidden_factors: tuple[str, ...]
    controllable: tuple[str, ...]
    episode_length: int
    spec: object | None = None

    def __post_init__(self):
        check_int("episode_length", self.episode_length)
        unknown = [f for f in (*self.hidden_factors, *self.controllable) if f not in self.factor_names]
        if unknown:
            raise ValueError(f"hidden_factors / controllable name factors not in factor_names "
                             f"({', '.join(self.factor_names)}): {', '.join(unknown)}")


def _check_arguments(methods: Sequence[str], *, mist: dict | None, mist_library: str, phase_frames: dict | None,
                     frames: int, frames_per_batch: int, probe_init: str, counts: dict[str, int]) -> None:
    """A ``ValueError`` naming the first bad argument of :func:`probing_table`, before any env step."""
    if not methods:
        raise ValueError(f"methods must be a non-empty list of {', '.join(METHODS)}, got {list(methods)!r}")
    for method in methods:
        check_choice("methods", method, METHODS)
    if len(set(methods)) != len(methods):
        raise ValueError(f"methods must name each method at most once, got {list(methods)!r}")
    for name, value in counts.items():
        check_int(name, value)
    check_int("frames", frames)
    check_int("frames_per_batch", frames_per_batch)
    if frames % frames_per_batch:
        raise ValueError(f"frames={frames} must be a multiple of frames_per_batch={frames_per_batch}")
    check_choice("probe_init", probe_init, PROBE_INITS)
    check_choice("mist_library", mist_library, SKILL_LIBRARIES)
    if "mist" in methods:
        if mist is None or phase_frames is None:
            raise ValueError("methods with 'mist' need mist (mist_probing's keyword arguments) and phase_frames")
        if set(phase_frames) != {"library", "scoring", "probing"} or phase_frames["library"] <= 0:
            raise ValueError(f"phase_frames must be mist_phase_frames' {{'library' > 0, 'scoring', 'probing'}}, "
                             f"got {phase_frames!r}")


def probing_table(methods: Sequence[str], *, scene: ProbingScene, probe_env: EnvBase, coverage_env: EnvBase,
                  make_train_env: Callable[[], EnvBase], make_world_model: Callable[[EnvBase, object], object],
                  make_library: Callable[[str, float], object], make_explorer: Callable[[], object] | None = None,
                  seed: int, device: torch.device | str = "cpu", frames: int, frames_per_batch: int,
                  world_model_updates: int, batch_size: int, seq_len: int, model_lr: float, probe_steps: int,
                  fit_steps: int, probe_init: str, probe_rounds: int = 1, mist: dict | None = None,
                  mist_library: str = "metra", separability_weight: float = 0.0, phase_frames: dict | None = None,
                  mist_lengths: dict | None = None, curious_replay: dict | None = None,
                  progress: bool = False) -> dict:
    """The probing table: one row of R^2 per method of ``methods`` (see :mod:`~.phase`), at ``frames`` env steps
    each.

    Args:
        methods: methods of :data:`~.phase.METHODS`, each at most once, in the order they run.
        scene: the env's factors (:class:`ProbingScene`).
        probe_env: the env the world models are probed on (``probe_rounds`` rollouts of its ``num_envs``
            episodes), re-seeded with ``seed + PROBE_SEED_OFFSET`` before every probe.
        coverage_env: the env the explorers' coverage and skill stats roll out on, re-seeded with
            ``seed + COVERAGE_SEED_OFFSET`` before every method's.
        make_train_env: a fresh env for one method's collection (seeded with ``seed``; closed by the caller).
        make_world_model: ``(env, device) -> DreamerV3 parts``: the world model every method's data trains, built
            from the global RNG (seeded with ``seed`` before each method's).
        make_library: ``(method, separability_weight) -> SkillLibrary`` (after ``torch.manual_seed(seed)``).
        make_explorer: ``() -> DisagreementExplorer`` for ``plan2explore`` (after ``torch.manual_seed(seed)``).
        seed, device: the seed every method starts from; where the networks train.
        frames, frames_per_batch: each method's env steps and the collector's batch.
        world_model_updates, batch_size, seq_len, model_lr: the world model's training
            (:func:`~.wm_probes.train_world_model`).
        probe_steps, fit_steps, probe_init: the probe's episode length, the probe MLP's updates and where its
            episodes start (:func:`~.wm_probes.probe_world_model`).
        mist: :func:`~.scoring.mist_probing`'s keyword arguments (``candidates``, ``factors``, ``rollout_length``,
            ``keep_skills``, ...), needed with ``"mist"`` in ``methods``.
        mist_library, separability_weight: mist's skill library (``diayn`` / ``metra``) and the weight of segment
            separability in its reward (> 0: a library of its own, trained with separability rounds over
            ``mist["factors"]``; 0: the first part of ``mist_library``'s own row, shared with it).
        phase_frames: mist's split of ``frames`` (:func:`~.phase.mist_phase_frames`).
        mist_lengths: the resolved rollout lengths (:func:`~.phase.resolve_mist_lengths`), reported in the stats.
        curious_replay: :class:`~.curious_replay.CuriousReplayAdapter`'s keyword arguments for that method.
        progress: show tqdm bars.

    Returns ``{method: {factor: r2, ..., "average": r2}, ..., "skill_stats": {method: {...}}, "timing":
    {method: {...}}}``, plus ``"per_factor"`` on the RoboSuite scene (whose rows are the paper's column groups,
    :func:`~mist_torchrl.evaluation.tables.probe_groups`).
    """
    _check_arguments(methods, mist=mist, mist_library=mist_library, phase_frames=phase_frames, frames=frames,
                     frames_per_batch=frames_per_batch, probe_init=probe_init,
                     counts={"world_model_updates": world_model_updates, "batch_size": batch_size,
                             "seq_len": seq_len, "probe_steps": probe_steps, "fit_steps": fit_steps,
                             "probe_rounds": probe_rounds})
    if "plan2explore" in methods and make_explorer is None:
        raise ValueError("methods with 'plan2explore' need make_explorer")
    run = _Run(methods, scene=scene, probe_env=probe_env, coverage_env=coverage_env, make_library=make_library,
               seed=seed, frames=frames, frames_per_batch=frames_per_batch, mist=mist, mist_library=mist_library,
               separability_weight=separability_weight, phase_frames=phase_frames, mist_lengths=mist_lengths,
               progress=progress, keep=replay_keys(make_world_model(probe_env, "cpu").loss))
    factor_index = [list(scene.factor_names).index(f) for f in scene.controllable]
    results, skill_stats, phases, per_factor = {}, {}, {}, {}
    random_cover = coverage(coverage_env, None, factor_index, steps=scene.episode_length)
    for method in methods:
        t0 = time.perf_counter()
        torch.manual_seed(seed)  # a method's row does not depend on the methods before it
        train_env = make_train_env()
        pbar = run.bar(f"{method}: explore", frames, "frame")
        library, skills, data, stats = run.explore(method, train_env, make_explorer, pbar)
        pbar.close()
        if data.frames != frames:
            raise RuntimeError(f"{method} collected {data.frames} env steps, not frames={frames}")
        explore_s = time.perf_counter() - t0
        if hasattr(train_env.base_env, "free"):  # the RoboSuite scene: this method's simulators are done
            train_env.base_env.free()
        stats.update(run.measure(library, skills, data, factor_index))
        stats["coverage_random"] = random_cover
        if library is not None and library.latent is not None:  # skills.input=latent: the explorer's world model
            stats["latent_world_model_updates"] = library.latent.updates
            stats["latent_world_model_losses"] = {k: round(v, 4) for k, v in library.latent.losses[-1].items()}
        torch.manual_seed(seed)  # the same initial world model for every method
        parts = make_world_model(probe_env, device)
        pbar = run.bar(f"{method}: world model", world_model_updates, "update")
        losses = train_world_model(parts, data, updates=world_model_updates, batch_size=batch_size, seq_len=seq_len,
                                   model_lr=model_lr, device=device, progress=pbar,
                                   curious_replay=curious_replay if method == "curious_replay" else None)
        pbar.close()
        wm_s = time.perf_counter() - t0 - explore_s
        # The probe env is re-seeded so that every method is probed on the same episodes.
        results[method] = probe_world_model(parts, probe_env, steps=probe_steps, seed=seed, probe_steps=fit_steps,
                                            init=probe_init, device=device, rounds=probe_rounds,
                                            env_seed=seed + PROBE_SEED_OFFSET)
        if scene.spec is None:  # the paper's columns (cube position, orientation, ... mass)
            per_factor[method] = results[method]
            results[method] = probe_groups(results[method])
        skill_stats[method] = stats
        phases[method] = {"explore_s": round(explore_s, 1), "world_model_s": round(wm_s, 1),
                          "probe_s": round(time.perf_counter() - t0 - explore_s - wm_s, 1),
                          "final_model_losses": {k: round(v, 4) for k, v in losses.items()}}
    return {**results, "skill_stats": skill_stats, "timing": phases, **({"per_factor": per_factor} if per_factor else {})}


class _Run:
    """One table's state across its methods: the shared first parts of skill libraries, and each method's
    collection (:meth:`explore`) and measurements of its data and explorer (:meth:`measure`)."""

    def __init__(self, methods, *, scene, probe_env, coverage_env, make_library, seed, frames, frames_per_batch,
                 mist, mist_library, separability_weight, phase_frames, mist_lengths, progress, keep):
        self.methods, self.scene, self.probe_env, self.coverage_env = list(methods), scene, probe_env, coverage_env
        self.make_library, self.seed, self.frames, self.frames_per_batch = make_library, seed, frames, frames_per_batch
        self.mist, self.mist_library, self.separability_weight = mist, mist_library, separability_weight
        self.split, self.lengths, self.progress, self.keep = phase_frames, mist_lengths, progress, keep
        self.libraries: dict[str, tuple] = {}

    def bar(self, desc: str, total: int, unit: str):
        return tqdm(total=total, desc=desc, unit=unit, disable=not self.progress, dynamic_ncols=True, leave=False)

    def new_library(self, name: str, separability_weight: float = 0.0):
        torch.manual_seed(self.seed)
        return self.make_library(name, separability_weight)

    def train_library(self, library, train_env, frames: int, data, pbar) -> None:
        collect(library.make_env(train_env), library.actor, frames, frames_per_batch=self.frames_per_batch,
                data=data, on_batch=library.train_on, keep=self.keep, progress=pbar)

    def library_first_part(self, name: str, train_env, pbar):
        """The library after ``phase_frames["library"]`` env steps, and those steps (shared by ``name`` and mist)."""
        if name not in self.libraries:
            library, data = self.new_library(name), ExplorationData()
            self.train_library(library, train_env, self.split["library"], data, pbar)
            self.libraries[name] = (library, data)
        else:
            pbar.update(self.split["library"])
        # what follows draws the same whether the first part ran now or before (in another method's row)
        torch.manual_seed(self.seed + 1)
        train_env.set_seed(self.seed + 1)
        return self.libraries[name]

    def explore(self, method: str, train_env, make_explorer, pbar) -> tuple:
        """``(library or None, kept skills or None, data, stats)`` of one method's ``frames`` env steps."""
        stats: dict = {}
        if method in ("random", "curious_replay"):
            data = ExplorationData()
            collect(train_env, None, self.frames, frames_per_batch=self.frames_per_batch, data=data, keep=self.keep,
                    progress=pbar)
            return None, None, data, stats
        if method != "mist":
            shared = "mist" in self.methods and self.mist_library == method and self.separability_weight == 0
            first, first_data = self.library_first_part(method, train_env, pbar) if shared else (None, None)
            if first is None:
                if method == "plan2explore":
                    torch.manual_seed(self.seed)
                    library = make_explorer()
                else:
                    library = self.new_library(method)
                data = ExplorationData()
                self.train_library(library, train_env, self.frames, data, pbar)
            else:  # continue a copy: mist keeps the library as it was after the first part
                library, data = copy.deepcopy(first), first_data.copy()
                self.train_library(library, train_env, self.frames - self.split["library"], data, pbar)
            rewards = library.history["intrinsic_reward"]
            quarter = max(len(rewards) // 4, 1)
            stats["intrinsic_reward_first_quarter"] = sum(rewards[:quarter]) / quarter
            stats["intrinsic_reward_last_quarter"] = sum(rewards[-quarter:]) / quarter
            stats["sac_updates"] = library.updates
            return library, None, data, stats
        return self.explore_mist(train_env, pbar, stats)

    def explore_mist(self, train_env, pbar, stats: dict) -> tuple:
        m, split = self.mist, self.split
        if self.separability_weight > 0:  # its own library, trained with separability in the SAC reward
            library = self.new_library(self.mist_library, self.separability_weight)
            first_data = ExplorationData()
            stats.update({f"library_{k}": v for k, v in library_phase(
                library, train_env, split["library"], data=first_data, frames_per_batch=self.frames_per_batch,
                factors=m["factors"], rollout_length=m["rollout_length"], seed=self.seed, keep=self.keep,
                progress=pbar).items()})
        else:  # the library's first part, shared with that method's own row
            library, first_data = self.library_first_part(self.mist_library, train_env, pbar)
        data = first_data.copy()
        phase = mist_probing(library, train_env, split["probing"], data=data, seed=self.seed,
                             frames_per_batch=self.frames_per_batch, keep=self.keep, progress=pbar, **m)
        scored = len(first_data.batches) + phase["scoring_batches"]
        for part, batches in (("scoring", data.batches[len(first_data.batches):scored]),
                              ("kept_skills", data.batches[scored:])):
            if self.scene.spec is not None:  # the factored POMDP knows when a hidden factor shows
                stats[f"revealed_fraction_{part}"] = revealed_fraction(self.probe_env.base_env,
                                                                       ExplorationData(batches))
        stats.update(phase["separability"], candidate_scores=[round(float(x), 4) for x in phase["scores"]],
                     kept=[int(i) for i in phase["order"][:m.get("keep_skills", 1)]], phase_frames=split,
                     lengths=self.lengths, scoring=m.get("scoring", "per_factor"),
                     scoring_encoder=m.get("scoring_encoder", "fresh"), scoring_split=m.get("scoring_split", "in_sample"))
        return library, phase["skills"], data, stats

    def measure(self, library, skills, data, factor_index: list[int]) -> dict:
        """What ``data`` revealed (factored scenes) and the explorer's stats and coverage on the coverage env."""
        stats = {}
        if self.scene.spec is not None:
            stats["revealed_fraction"] = revealed_fraction(self.probe_env.base_env, data)
        if library is not None:
            self.coverage_env.set_seed(self.seed + COVERAGE_SEED_OFFSET)  # the same start states for every method
            cover_skill_env = library.make_env(self.coverage_env, skills)
            roll = rollout_policy(cover_skill_env, library.actor, self.scene.episode_length)
            stats.update(library.stats(roll))
            stats["coverage"] = coverage(cover_skill_env, library.actor, factor_index, steps=self.scene.episode_length)
        return stats
