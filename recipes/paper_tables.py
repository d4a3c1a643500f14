"""The paper's experiment grid by one command: methods x suites x tasks x seeds at a named budget.

    python recipes/paper_tables.py                              # budget=ci: minutes on CPU
    python recipes/paper_tables.py budget=small                 # hours on CPU
    python recipes/paper_tables.py budget=paper dry_run=true    # the paper's grid and its env steps
    python recipes/paper_tables.py out=my_grid jobs=2 suites=[factored]

Every run is the command a user would type (``python recipes/mist_dreamer.py ...``,
``recipes/mist_ppo.py`` or ``recipes/mist_sac.py``), run as its own process in
``<out>/runs/<suite>/<task>/<method>/seed<k>`` with its log (``log.txt``), the command
(``command.json``) and its result JSON (``result.json``). Before anything trains, every run's
overrides are checked by its recipe's own validation. A run whose ``result.json`` exists is reused,
so a killed grid continues where it stopped; an unfinished world model resumes from its last
checkpoint; a run folder made with other overrides is refused (use another ``out=``).

At the end, ``<out>`` holds ``tables.md`` (the paper's layout: one row per task, one column per
method, mean ± standard error over seeds), ``runs.csv`` (every run) and ``curves/*.png`` (eval
return against env steps, mean and standard error over seeds, as the paper's figures).

The methods (``budget.methods``): ``mist_wm`` and ``dreamer_v3`` are ``mist_dreamer.py`` with MIST on
and off, scored by their own Dreamer actor; ``policy_mist`` / ``policy_latent`` /
``policy_observation`` are the suite's policy recipe (``algo``: PPO or SAC, as the paper trains its
reported policies) on the MIST states of ``mist_wm``'s world model, on its whole latent, and on raw
observations; ``policy_mist_adapted`` keeps training the world model on the policy's data
(``adapt.enabled=true``, the paper's "Adaptation" rows); ``wo_mask`` / ``wo_mi`` / ``wo_sufficiency``
are the world-model ablations.

This file holds the grid's configuration (its checks, the methods' overrides, one :class:`GridRun` per run); running
the runs and writing the tables is :mod:`mist_torchrl.evaluation.grid`.
"""

from __future__ import annotations

import functools
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, ListConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))

from config_checks import CONFIG_DIR, ConfigError, check_overrides, need, positive_int
from dreamer_config import validate_config
from mist_ppo import PPO_CONFIG_DIR, validate_ppo_config
from mist_sac import SAC_CONFIG_DIR, validate_sac_config

from mist_torchrl.envs import SUITES, SpecError
from mist_torchrl.evaluation.grid import GridRun, git_commit, grid_summary, mark_existing, run_grid, write_grid_outputs

RECIPES = Path(__file__).resolve().parent
TABLES_CONFIG_DIR = CONFIG_DIR / "paper_tables"
# Policy runs are checked before the world models they read exist: their validation skips that one check.
ALGOS = {"ppo": ("mist_ppo", PPO_CONFIG_DIR, functools.partial(validate_ppo_config, check_world_model=False)),
         "sac": ("mist_sac", SAC_CONFIG_DIR, functools.partial(validate_sac_config, check_world_model=False))}
WORLD_MODEL_RECIPE = ("mist_dreamer", CONFIG_DIR, validate_config)


@dataclass(frozen=True)
class Method:
    kind: str                  # world_model | policy
    overrides: tuple[str, ...]
    label: str                 # "{algo}" is replaced by the suite's policy algorithm
    reads: str | None = None   # the world-model method whose checkpoints a policy run reads


METHODS = {
    "mist_wm": Method("world_model", ("mist.enabled=true",), "MIST-WM (Dreamer actor)"),
    "dreamer_v3": Method("world_model", ("mist.enabled=false",), "DreamerV3 (Dreamer actor)"),
    "policy_mist": Method("policy", ("policy.input=mist",), "{algo} on MIST states", reads="mist_wm"),
    "policy_mist_adapted": Method("policy", ("policy.input=mist", "adapt.enabled=true"),
                                  "{algo} on MIST states, world model adapted", reads="mist_wm"),
    "policy_latent": Method("policy", ("policy.input=latent",), "{algo} on the whole latent", reads="mist_wm"),
    "policy_observation": Method("policy", ("policy.input=observation",), "{algo} on raw observations"),
    "wo_mask": Method("world_model", ("mist.enabled=true", "mist.mask=false"), "w/o mask"),
    "wo_mi": Method("world_model", ("mist.enabled=true", "mist.mi_weight=0.0"), "w/o MI"),
    "wo_sufficiency": Method("world_model", ("mist.enabled=true", "mist.sufficiency=0.0"), "w/o sufficiency"),
}
MAIN_COLUMNS = ("policy_mist", "policy_mist_adapted", "mist_wm", "dreamer_v3", "policy_latent", "policy_observation")
ABLATION_COLUMNS = ("mist_wm", "wo_mask", "wo_mi", "wo_sufficiency")


# --------------------------------------------------------------------------- the grid
def load_config(argv: list[str]) -> DictConfig:
    """The paper_tables config with ``argv`` overrides, checked (one-line :class:`ConfigError`)."""
    (cfg,) = check_overrides(argv, config_dir=TABLES_CONFIG_DIR, validate=validate_grid_config)
    return cfg


def validate_grid_config(cfg: DictConfig) -> None:
    b = cfg.budget
    for key in ("dry_run", "stop_on_error", "progress"):
        value = OmegaConf.select(cfg, key)
        need(isinstance(value, bool), key, value, "valid choices: true, false")
    positive_int(cfg, "jobs")
    need(isinstance(cfg.out, str) and cfg.out != "", "out", cfg.out, "must be a folder path")
    _int_list(b.seeds, "budget.seeds")
    need(isinstance(b.methods, ListConfig) and len(b.methods) > 0, "budget.methods", b.methods,
         f"a non-empty list of: {', '.join(METHODS)}")
    for m in b.methods:
        need(m in METHODS, "budget.methods", m, f"valid methods: {', '.join(METHODS)}")
        reads = METHODS[m].reads
        need(reads is None or reads in b.methods, "budget.methods", m,
             f"reads the world models of {reads}: add {reads} to budget.methods")
    need(isinstance(b.suites, DictConfig) and len(b.suites) > 0, "budget.suites", b.suites,
         f"a mapping of suite -> settings; suites: {', '.join(SUITES)}")
    for suite, s in b.suites.items():
        need(suite in SUITES, "budget.suites", suite, f"valid suites: {', '.join(SUITES)}")
        where = f"budget.suites.{suite}"
        unknown = set(s) - {"tasks", "algo", "frames", "seeds", "world_model", "policy"}
        need(not unknown, where, sorted(unknown), "valid keys: tasks, algo, frames, seeds, world_model, policy")
        need(isinstance(s.get("tasks"), ListConfig) and len(s.tasks) > 0, f"{where}.tasks", s.get("tasks"),
             "a non-empty list of task names")
        need(s.get("algo") in ALGOS, f"{where}.algo", s.get("algo"), f"valid choices: {', '.join(ALGOS)}")
        frames = s.get("frames")
        need(frames is None or (isinstance(frames, int) and frames > 0), f"{where}.frames", frames,
             "a positive int, or null for the presets' own")
        if s.get("seeds") is not None:
            _int_list(s.seeds, f"{where}.seeds")
        for key in ("world_model", "policy"):
            value = s.get(key)
            need(isinstance(value, ListConfig) and all(isinstance(v, str) for v in value), f"{where}.{key}", value,
                 "a list of recipe overrides (key=value strings); [] for none")
    if cfg.suites is not None:
        need(isinstance(cfg.suites, ListConfig), "suites", cfg.suites, "a list of suites, or null for all")
        for suite in cfg.suites:
            need(suite in b.suites, "suites", suite, f"the budget's suites: {', '.join(b.suites)}")


def _int_list(value, key: str) -> None:
    need(isinstance(value, ListConfig) and len(value) > 0 and all(isinstance(v, int) and v >= 0 for v in value)
         and len(set(value)) == len(value), key, value, "a non-empty list of distinct ints >= 0")


def build_grid(cfg: DictConfig) -> list[GridRun]:
    """Every run of the budget, world models first; each run's overrides checked by its recipe before any
    compute (:class:`ConfigError` names the run). Runs already in ``cfg.out`` are marked done / resume."""
    b, out = cfg.budget, Path(cfg.out)
    runs: list[GridRun] = []
    suites = [s for s in b.suites if cfg.suites is None or s in cfg.suites]
    for suite in suites:
        s = b.suites[suite]
        seeds = list(s.seeds if s.get("seeds") is not None else b.seeds)
        for task in s.tasks:
            world_models: dict[tuple[str, int], GridRun] = {}
            ordered = sorted(b.methods, key=lambda m: METHODS[m].kind != "world_model")
            for method in ordered:
                m = METHODS[method]
                recipe, config_dir, validate = WORLD_MODEL_RECIPE if m.kind == "world_model" else ALGOS[s.algo]
                base = [f"env={suite}", f"env.task={task}", *(s.world_model if m.kind == "world_model" else s.policy),
                        *m.overrides]
                if s.frames is not None:
                    base.append(f"collector.total_frames={s.frames}")
                pending = ["policy.world_model=pending"] if m.reads else []  # each seed's own, set below
                checked = _check_run(f"{suite}/{task}/{method}", base + pending, config_dir, validate)
                frames = int(checked.collector.total_frames)
                for seed in seeds:
                    folder = out / "runs" / suite / task / method / f"seed{seed}"
                    argv = [*base, f"seed={seed}", "logger.progress=false", f"hydra.run.dir={folder}",
                            f"eval.out={folder / 'result.json'}"]
                    reads = None
                    if m.kind == "world_model":
                        argv += [f"checkpoint.every={math.ceil(frames / 4)}", f"checkpoint.dir={folder / 'checkpoints'}",
                                 "checkpoint.keep=1"]
                    elif m.reads is not None:
                        reads = world_models[(m.reads, seed)]
                        argv.append(f"policy.world_model={reads.folder / 'checkpoints'}")
                    run = GridRun(suite, str(task), method, seed, recipe, RECIPES / f"{recipe}.py", m.kind, argv,
                                  folder, frames, reads)
                    if m.kind == "world_model":
                        world_models[(method, seed)] = run
                    try:
                        mark_existing(run)
                    except ValueError as err:
                        raise ConfigError(str(err)) from None
                    runs.append(run)
    return runs


def _check_run(name: str, overrides: list[str], config_dir: Path, validate) -> DictConfig:
    try:
        (checked,) = check_overrides(overrides, config_dir=config_dir, validate=validate)
    except (ConfigError, SpecError) as err:
        raise ConfigError(f"run {name}: {err}") from None
    return checked


def write_outputs(cfg: DictConfig, runs: list[GridRun]) -> dict:
    """``tables.md``, ``runs.csv`` and ``curves/*.png`` in ``cfg.out`` from every finished run; returns their paths."""
    b = cfg.budget
    intro = (f"Written by `python recipes/paper_tables.py budget={b.name}` at commit {git_commit(RECIPES)}. Cells: "
             "mean ± standard error over seeds (a single seed: its value). Policy runs count their own env "
             "steps; the world model they read trained for its own. Every run: `runs.csv`.")
    return write_grid_outputs(cfg.out, runs, algos={suite: s.algo for suite, s in b.suites.items()},
                              labels={m: METHODS[m].label for m in b.methods}, main_columns=MAIN_COLUMNS,
                              ablation_columns=ABLATION_COLUMNS, title=f"# Paper tables (budget={b.name})",
                              intro=intro)


def main(argv: list[str]) -> int:
    try:
        cfg = load_config(argv)
        runs = build_grid(cfg)
    except (ConfigError, SpecError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print("\n".join(grid_summary(runs, title=f"paper_tables budget={cfg.budget.name}: {len(runs)} runs in {cfg.out}")))
    if cfg.dry_run:
        return 0
    run_grid(runs, jobs=cfg.jobs, stop_on_error=cfg.stop_on_error, progress=cfg.progress)
    paths = write_outputs(cfg, runs)
    failed = [r for r in runs if r.status in ("failed", "skipped")]
    print(f"wrote {paths['tables']}, {paths['csv']} and {len(paths['plots'])} plots in {paths['tables'].parent}")
    for r in failed:
        print(f"{r.status}: {r.name} ({r.error}); log: {r.folder / 'log.txt'}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
