"""The paper's experiment grid by one command: methods x suites x tasks x seeds at a named budget.

    python recipes/paper_tables.py                              # budget=ci: minutes on CPU
    python recipes/paper_tables.py budget=small                 # hours on CPU
    python recipes/paper_tables.py budget=paper dry_run=true    # the paper's grid, its env steps, <out>/commands.json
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

Sequence settings (``budget.sequences``: the paper's skill, compositional and unseen-task generalization, Appendix
"Generalization tasks"): each maps a name to its ``sources`` and ``targets`` (``sequence.tasks`` entries). One table
row per target: ``mist_wm_prior`` is ``mist_dreamer.py sequence.tasks=[sources..., target] sequence.targets=1
sequence.prior=true`` with the setting's curriculum (the sources in the curriculum's order, the target last); with
several targets one run holds them all (``sequence.tasks=[sources..., targets...] sequence.targets=<n>
sequence.branch=true``: the sources trained once, each target from the agent the sources left, as one run per target
would start it);
``dreamer_finetune`` the same sequence with MIST off, no growth, the given order (DreamerV3 fine-tuned);
``dreamer_scratch`` DreamerV3 on the target alone; ``wo_curriculum`` ``mist_wm_prior`` with
``sequence.curriculum=random`` (the paper's w/o-curriculum ablation). Their table reports the target task's figures
(:func:`~mist_torchrl.evaluation.grid.target_figures`), beside the paper's where its text gives them.

This file holds the grid's configuration (its checks, the methods' overrides, one :class:`GridRun` per run); running
the runs and writing the tables is :mod:`mist_torchrl.evaluation.grid`.
"""

from __future__ import annotations

import functools
import json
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
from task_sequence import CURRICULA, parse_task

from mist_torchrl.envs import SUITES, SpecError
from mist_torchrl.envs.common import MissingDependencyError
from mist_torchrl.envs.make import canonical_task, suite_tasks
from mist_torchrl.evaluation.grid import GridRun, git_commit, grid_summary, mark_existing, run_grid, write_grid_outputs

RECIPES = Path(__file__).resolve().parent
TABLES_CONFIG_DIR = CONFIG_DIR / "paper_tables"
# Policy runs are checked before the world models they read exist: their validation skips that one check.
ALGOS = {"ppo": ("mist_ppo", PPO_CONFIG_DIR, functools.partial(validate_ppo_config, check_world_model=False)),
         "sac": ("mist_sac", SAC_CONFIG_DIR, functools.partial(validate_sac_config, check_world_model=False))}
WORLD_MODEL_RECIPE = ("mist_dreamer", CONFIG_DIR, validate_config)


@dataclass(frozen=True)
class Method:
    kind: str                  # world_model | policy | sequence (a row of a sequence setting; budget.sequences)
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
    # sequence settings: the setting's curriculum (sequence.curriculum=...) comes before these overrides
    "mist_wm_prior": Method("sequence", ("mist.enabled=true", "sequence.prior=true"), "MIST-WM (prior)"),
    "dreamer_finetune": Method("sequence", ("mist.enabled=false", "sequence.prior=true", "sequence.grow=0",
                                            "sequence.curriculum=fixed"), "DreamerV3 fine-tuned"),
    "dreamer_scratch": Method("sequence", ("mist.enabled=false",), "DreamerV3 from scratch"),
    "wo_curriculum": Method("sequence", ("mist.enabled=true", "sequence.prior=true", "sequence.curriculum=random"),
                            "MIST-WM w/o curriculum"),
}
MAIN_COLUMNS = ("policy_mist", "policy_mist_adapted", "mist_wm", "dreamer_v3", "policy_latent", "policy_observation")
ABLATION_COLUMNS = ("mist_wm", "wo_mask", "wo_mi", "wo_sufficiency")
SEQUENCE_COLUMNS = ("mist_wm_prior", "dreamer_finetune", "dreamer_scratch", "wo_curriculum")
SEQUENCE_KEYS = ("sources", "targets", "curriculum", "frames", "target_frames", "seeds", "world_model")
# The paper's figures for a target task, where its text gives one: only Table "Ablation comparing METRA and DIAYN as
# skill-library initializers" (tab:diayn_ablation), row Coffee-push, column "Ours (METRA)" (MIST-WM). Fig. res_gen /
# res_gen_short (the other targets) are figures without numbers in the text.
PAPER_FIGURES = {("metaworld/coffee-push", "success_rate"): "0.89 ± 0.05 (Table tab:diayn_ablation, Ours (METRA))"}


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
    need(not Path(cfg.out).is_file(), "out", cfg.out, "is a file; give a folder path")
    try:  # made now (every grid writes it): a folder that cannot be made is named before anything runs
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"out={cfg.out!r}: the folder cannot be made ({err.strerror})") from None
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
    validate_sequences(cfg)
    if cfg.suites is not None:
        need(isinstance(cfg.suites, ListConfig), "suites", cfg.suites, "a list of suites, or null for all")
        for suite in cfg.suites:
            need(suite in b.suites, "suites", suite, f"the budget's suites: {', '.join(b.suites)}")


def validate_sequences(cfg: DictConfig) -> None:
    """``budget.sequences`` (name -> sources, targets, curriculum, frames, target_frames, seeds, world_model) and the
    ``sequences`` filter: every entry a task of its suite (one line naming the setting and the entry)."""
    sequences = OmegaConf.select(cfg, "budget.sequences")
    need(sequences is None or isinstance(sequences, DictConfig), "budget.sequences", sequences,
         "a mapping of setting name -> {sources, targets, ...}, or null for none")
    for name, s in (sequences or {}).items():
        where = f"budget.sequences.{name}"
        need(name not in SUITES and "/" not in name, "budget.sequences", name,
             f"a setting's name is neither a suite ({', '.join(SUITES)}) nor holds '/'")
        need(isinstance(s, DictConfig), where, s, f"a mapping with keys {', '.join(SEQUENCE_KEYS)}")
        unknown = set(s) - set(SEQUENCE_KEYS)
        need(not unknown, where, sorted(unknown), f"valid keys: {', '.join(SEQUENCE_KEYS)}")
        for key in ("sources", "targets"):
            need(isinstance(s.get(key), ListConfig) and len(s[key]) > 0, f"{where}.{key}", s.get(key),
                 "a non-empty list of sequence.tasks entries (suite/task, a factored spec name or path)")
            for entry in s[key]:
                _check_entry(f"{where}.{key}", str(entry))
        need(s.get("curriculum") in CURRICULA, f"{where}.curriculum", s.get("curriculum"),
             f"the curriculum of mist_wm_prior; valid choices: {', '.join(CURRICULA)}")
        for key in ("frames", "target_frames"):
            value = s.get(key)
            need(value is None or (isinstance(value, int) and not isinstance(value, bool) and value > 0),
                 f"{where}.{key}", value, "a positive int, or null for the presets' own")
        if s.get("seeds") is not None:
            _int_list(s.seeds, f"{where}.seeds")
        value = s.get("world_model")
        need(isinstance(value, ListConfig) and all(isinstance(v, str) for v in value), f"{where}.world_model", value,
             "a list of mist_dreamer.py overrides (key=value strings); [] for none")
    if cfg.get("sequences") is not None:
        need(isinstance(cfg.sequences, ListConfig), "sequences", cfg.sequences, "a list of settings, or null for all")
        for name in cfg.sequences:
            need(name in (sequences or {}), "sequences", name,
                 f"the budget's sequence settings: {', '.join(sequences or {}) or '(none)'}")


def _check_entry(where: str, entry: str) -> None:
    """One ``sequence.tasks`` entry of a setting: a task of its suite (:class:`ConfigError` naming it)."""
    try:
        suite, task, _ = parse_task(entry)
        tasks = suite_tasks(suite) if suite != "factored" else None
    except (ConfigError, MissingDependencyError) as err:
        raise ConfigError(f"{where}: {err}") from None
    need(tasks is None or canonical_task(suite, task) in tasks, where, entry,
         f"unknown {suite} task {task!r}; valid {suite} tasks: {', '.join(tasks or [])}")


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
            ordered = sorted((m for m in b.methods if METHODS[m].kind != "sequence"),
                             key=lambda m: METHODS[m].kind != "world_model")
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
    return runs + sequence_runs(cfg)


def sequence_runs(cfg: DictConfig) -> list[GridRun]:
    """The sequence settings' runs (one row per setting, target, sequence method and seed), each checked by
    ``mist_dreamer.py``'s validation. A setting with one target: one run per row, in
    ``<out>/runs/sequences/<setting>/<target>/<method>/seed<k>``. With several targets the sequence methods run
    once for all of them (``sequence.branch=true``: the sources trained once, every target from the agent they
    left), in ``<out>/runs/sequences/<setting>/branched/<method>/seed<k>``: the rows of the later targets share the
    first one's process (``GridRun.shares``); the from-scratch baseline runs per target."""
    b, out = cfg.budget, Path(cfg.out)
    methods = [m for m in b.methods if METHODS[m].kind == "sequence"]
    runs: list[GridRun] = []
    for name, s in (OmegaConf.select(b, "sequences") or {}).items():
        if cfg.get("sequences") is not None and name not in cfg.sequences:
            continue
        seeds, targets = list(s.seeds if s.get("seeds") is not None else b.seeds), list(map(str, s.targets))
        for method in methods:
            scratch = method == "dreamer_scratch"
            groups = [[t] for t in targets] if scratch or len(targets) == 1 else [targets]
            for group in groups:
                base = sequence_overrides(s, targets=group, method=method)
                tag = parse_task(group[0])[1] if len(group) == 1 else "branched"
                checked = _check_run(f"{name}/{tag}/{method}", base, CONFIG_DIR, validate_config)
                per_task = int(checked.collector.total_frames)
                last = per_task if scratch or checked.sequence.target_frames is None else int(
                    checked.sequence.target_frames)
                frames = last * len(group) + (0 if scratch else per_task * len(s.sources))
                for seed in seeds:
                    folder = out / "runs" / "sequences" / name / tag / method / f"seed{seed}"
                    argv = [*base, f"seed={seed}", "logger.progress=false", f"hydra.run.dir={folder}",
                            f"eval.out={folder / 'result.json'}",
                            f"checkpoint.every={math.ceil(min(per_task, last) / 4)}",
                            f"checkpoint.dir={folder / 'checkpoints'}", "checkpoint.keep=1"]
                    owner = None
                    for target in group:
                        run = GridRun(name, parse_task(target)[1], method, seed, "mist_dreamer",
                                      RECIPES / "mist_dreamer.py", "world_model", argv, folder, frames, setting=name,
                                      target=None if scratch else target, shares=owner)
                        try:
                            mark_existing(run)
                        except ValueError as err:
                            raise ConfigError(str(err)) from None
                        runs.append(run)
                        owner = owner or run
    return runs


def sequence_overrides(setting: DictConfig, *, targets: list[str], method: str) -> list[str]:
    """``mist_dreamer.py``'s overrides of one sequence method: the sequence ``[sources..., targets...]`` with the
    targets held last (several: ``sequence.branch=true``, each from the sources' agent), or (``dreamer_scratch``,
    one target) a single-task run on the target with its frames."""
    frames, target_frames = setting.get("frames"), setting.get("target_frames")
    if method == "dreamer_scratch":
        (target,) = targets
        suite, task, spec = parse_task(target)
        env = [f"env={suite}", f"env.task={task}"] + ([f"env.spec={spec}"] if spec else [])
        steps = target_frames if target_frames is not None else frames
        return [*env, *setting.world_model, *METHODS[method].overrides] + (
            [f"collector.total_frames={steps}"] if steps is not None else [])
    suite = parse_task(targets[0])[0]
    tasks = ",".join([*map(str, setting.sources), *targets])
    argv = [f"env={suite}", *setting.world_model, f"sequence.tasks=[{tasks}]", f"sequence.targets={len(targets)}"]
    if len(targets) > 1:
        argv.append("sequence.branch=true")
    argv += [f"sequence.curriculum={setting.curriculum}", *METHODS[method].overrides]
    if frames is not None:
        argv.append(f"collector.total_frames={frames}")
    if target_frames is not None:
        argv.append(f"sequence.target_frames={target_frames}")
    return argv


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
    paper = {}
    for name, s in (OmegaConf.select(b, "sequences") or {}).items():
        for target in map(str, s.targets):
            paper.update({(f"{name}/{parse_task(target)[1]}", key): text for (entry, key), text in PAPER_FIGURES.items()
                          if entry == target})
    return write_grid_outputs(cfg.out, runs, algos={suite: s.algo for suite, s in b.suites.items()},
                              labels={m: METHODS[m].label for m in b.methods}, main_columns=MAIN_COLUMNS,
                              ablation_columns=ABLATION_COLUMNS, title=f"# Paper tables (budget={b.name})",
                              intro=intro, sequence_columns=SEQUENCE_COLUMNS, paper_figures=paper)


def main(argv: list[str]) -> int:
    try:
        cfg = load_config(argv)
        runs = build_grid(cfg)
    except (ConfigError, SpecError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    n_sequence = sum(r.setting is not None and r.shares is None for r in runs)
    n_single = sum(r.setting is None for r in runs)
    title = f"paper_tables budget={cfg.budget.name}: {n_single} runs in {cfg.out}" + (
        f" and {n_sequence} runs of sequence settings" if n_sequence else "")
    print("\n".join(grid_summary(runs, title=title)))
    if cfg.dry_run:  # every run's command, for a user to read or run by hand (nothing else is written)
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        tasks = {}  # a branched run once, naming its targets
        for r in runs:
            tasks.setdefault(id(r.shares or r), []).append(r.task)
        commands = [{"suite": r.suite, "task": ",".join(tasks[id(r)]), "method": r.method, "seed": r.seed,
                     "recipe": r.recipe, "argv": list(r.argv)} for r in runs if r.shares is None]
        (Path(cfg.out) / "commands.json").write_text(json.dumps(commands, indent=1))
        print(f"wrote {Path(cfg.out) / 'commands.json'} (every run's recipe and overrides)")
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
