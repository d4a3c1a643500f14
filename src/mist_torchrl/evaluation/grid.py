"""An experiment grid of recipe runs, each its own process, and the paper's tables from their result JSONs.

A :class:`GridRun` is one recipe command in its own folder (``log.txt``, ``command.json``, ``result.json``);
:func:`mark_existing` finds what a folder already holds (a finished run is reused, an unfinished world model
resumes from its last checkpoint, a folder made with other overrides is refused); :func:`run_grid` runs what is
left, ``jobs`` at a time, each policy after the world model it reads; :func:`grid_summary` is the plan in lines,
and :func:`write_grid_outputs` writes ``tables.md`` (one row per task, one column per method, mean ± standard error
over seeds, as :func:`~mist_torchrl.evaluation.tables.markdown_table`), ``runs.csv`` and ``curves/*.png``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from mist_torchrl.evaluation.tables import format_cell, markdown_table, mean_se, plot_learning_curves, write_csv

__all__ = ["CSV_FIELDS", "KINDS", "GridRun", "git_commit", "grid_summary", "launch", "mark_existing", "run_grid",
           "target_figures", "write_grid_outputs"]

KINDS = ("world_model", "policy")
"""What a run trains: a world model (with its own actor), or a policy (that may read a world model's checkpoints)."""
STATUSES = ("pending", "resume", "done", "ran", "failed", "skipped")
"""A run's status: to run, to resume from its checkpoint, reused (``done``), ``ran`` now, ``failed``, ``skipped``."""
CSV_FIELDS = ("suite", "task", "method", "seed", "status", "recipe", "frames", "eval_return", "normalized_return",
              "success_rate", "random_return", "oracle_return", "mask_f1", "wall_time_s", "run_dir", "command")
MEASURES = (("eval_return", "Eval return", 1),
            ("normalized_return", "Normalized return ((return - random) / (oracle - random))", 2),
            ("success_rate", "Success rate", 2))


@dataclass
class GridRun:
    """One run of the grid: ``python <script> <argv>`` in ``folder``.

    Args:
        suite, task, method, seed: where it sits in the grid.
        recipe: the recipe's name (``mist_dreamer``, ``mist_ppo``, ...); ``script``: its file.
        kind: one of :data:`KINDS`.
        argv: the recipe's overrides (without ``resume=``, which :func:`launch` adds).
        folder: the run's folder; ``frames``: its env steps; ``reads``: the world-model run it reads.
        setting: the sequence setting (skill / compositional generalization) the run belongs to, or None for a
            single-task run (then ``suite`` is the setting's name and ``task`` its target's short name).
        target: the ``sequence.tasks`` entry whose figures the run reports (:func:`target_figures`); None: the
            whole result (a single-task run, e.g. a sequence setting's from-scratch baseline).
        shares: the run whose process writes this one's result (a branched sequence run holds several targets:
            one row per target, one process), or None. A sharing run is not launched; its status follows that run's.
    """

    suite: str
    task: str
    method: str
    seed: int
    recipe: str
    script: Path
    kind: str
    argv: list[str]
    folder: Path
    frames: int = 0
    reads: GridRun | None = None
    setting: str | None = None
    target: str | None = None
    shares: GridRun | None = None
    status: str = "pending"
    error: str | None = None
    extra: list[str] = field(default_factory=list)  # added at launch (resume=...)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {', '.join(STATUSES)}, got {self.status!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        if self.shares is not None and (self.shares.shares is not None or self.shares.folder != self.folder):
            raise ValueError(f"run {self.name} shares {self.shares.name}: it must be a launched run with the same "
                             f"folder ({self.shares.folder} against {self.folder})")

    @property
    def name(self) -> str:
        return f"{self.suite}/{self.task}/{self.method}/seed{self.seed}"

    @property
    def result_path(self) -> Path:
        return self.folder / "result.json"

    def command(self) -> list[str]:
        return [sys.executable, str(self.script), *self.argv, *self.extra]

    def result(self) -> dict:
        return json.loads(self.result_path.read_text())

    def figures(self) -> dict:
        """The figures the tables report: the result, or its target task's (:func:`target_figures`)."""
        return target_figures(self.result(), self.target)


def target_figures(result: dict, target: str | None) -> dict:
    """The figures of ``target`` in a sequence result (the last entry of ``result["tasks"]`` named ``target``: its
    eval return, success rate, eval curve, ...); ``target=None``: ``result`` itself (a single-task result). A
    ``ValueError`` names the target and the tasks the result holds when it is not there."""
    if target is None:
        return result
    tasks = result.get("tasks") if isinstance(result.get("tasks"), list) else []
    found = [t for t in tasks if t.get("name") == target]
    if not found:
        raise ValueError(f"target {target!r} is not among the result's tasks: "
                         f"{', '.join(str(t.get('name')) for t in tasks) or '(none: not a sequence result)'}")
    return found[-1]


def _has_checkpoint(folder: Path) -> bool:
    """A single run's ``latest``, or a task sequence's boundary state or a task's own ``latest``."""
    return (folder / "latest").is_file() or any(folder.glob("boundary_*/sequence.pt")) or \
        any(folder.glob("task_*/latest"))


def mark_existing(run: GridRun) -> None:
    """Mark ``run`` ``done`` if its folder holds its result, ``resume`` if it holds a checkpoint; a ``ValueError``
    if the folder was made with other overrides (naming the run and the differing ones)."""
    saved = run.folder / "command.json"
    if saved.is_file():
        before = json.loads(saved.read_text())["argv"]
        if before != run.argv:
            changed = sorted(set(before) ^ set(run.argv))
            raise ValueError(f"run {run.name} in {run.folder} was made with other overrides (differing: "
                             f"{', '.join(changed)}); use another out= or delete that folder")
    if run.result_path.is_file():
        run.status = "done"
    elif _has_checkpoint(run.folder / "checkpoints"):
        run.status = "resume"


def launch(run: GridRun) -> GridRun:
    """Run one recipe process; ``run.status`` becomes ran or failed."""
    run.folder.mkdir(parents=True, exist_ok=True)
    (run.folder / "command.json").write_text(json.dumps({"recipe": run.recipe, "argv": run.argv}, indent=1))
    run.extra = [f"resume={run.folder / 'checkpoints'}"] if run.status == "resume" else []
    with open(run.folder / "log.txt", "a") as log:
        log.write(f"$ {' '.join(run.command())}\n")
        log.flush()
        code = subprocess.run(run.command(), stdout=log, stderr=subprocess.STDOUT, check=False).returncode
    if code == 0 and run.result_path.is_file():
        run.status = "ran"
    else:
        run.status = "failed"
        tail = (run.folder / "log.txt").read_text().strip().splitlines()[-1:] or [""]
        run.error = f"exit status {code}: {tail[0][:300]}"
    return run


def run_grid(runs: list[GridRun], *, jobs: int = 1, stop_on_error: bool = False,
             progress: bool = False) -> list[GridRun]:
    """Run every run not done yet, ``jobs`` at a time, each after the world model it reads (a run whose world
    model failed is skipped; ``stop_on_error``: skip every run left after the first failure). A run that shares
    another's process (``GridRun.shares``) is not launched: it takes that run's status at the end."""
    from tqdm import tqdm

    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    todo = [r for r in runs if r.status in ("pending", "resume") and r.shares is None]
    bar = tqdm(total=len(todo), desc="paper_tables", unit="run", disable=not progress)
    running: dict = {}
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        while todo or running:
            for run in list(todo):
                if len(running) >= jobs:
                    break
                if run.reads is not None and run.reads.status in ("failed", "skipped"):
                    run.status, run.error = "skipped", f"its world model {run.reads.name} failed"
                    todo.remove(run)
                    bar.update(1)
                elif run.reads is None or run.reads.status in ("done", "ran"):
                    todo.remove(run)
                    running[pool.submit(launch, run)] = (run, time.perf_counter())
            if not running:  # nothing could start: only runs whose world model never finished are left
                for run in todo:
                    run.status, run.error = "skipped", "its world model did not finish"
                bar.update(len(todo))
                todo.clear()
                continue
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                run, start = running.pop(future)
                future.result()
                bar.update(1)
                tqdm.write(f"{run.name}: {run.status} in {time.perf_counter() - start:.0f} s" +
                           (f" ({run.error})" if run.error else f", eval return {run.figures()['eval_return']:.1f}"))
                if run.status == "failed" and stop_on_error:
                    for other in todo:
                        other.status, other.error = "skipped", "stop_on_error after a failed run"
                    todo.clear()
    bar.close()
    for run in runs:
        if run.shares is not None and run.status in ("pending", "resume"):
            run.status, run.error = run.shares.status, run.shares.error
    return runs


def grid_summary(runs: Sequence[GridRun], *, title: str) -> list[str]:
    """The grid in lines: ``title``, one line per suite / task / method (its seeds, env steps each, how many are
    done), then the total env steps (world models, policies, left to run) of the single-task runs, and those of
    the sequence settings' runs (their rows: setting / target / method) when there are some."""
    groups: dict = {}
    for r in runs:
        groups.setdefault((r.suite, r.task, r.method), []).append(r)
    wide = max([10, *(len(r.suite) for r in runs)])
    header = f"{'suite':<{wide}} {'task':<16} {'method':<20} {'recipe':<13} {'seeds':<12} {'env steps':>12}  done"
    lines = [title, header]
    for (suite, task, method), rs in groups.items():
        seeds = ",".join(str(r.seed) for r in rs)
        done = sum(r.status == "done" for r in rs)
        lines.append(f"{suite:<{wide}} {task:<16} {method:<20} {rs[0].recipe:<13} {seeds:<12} {rs[0].frames:>12,}  "
                     f"{done}/{len(rs)}")
    single = [r for r in runs if r.setting is None]
    world = sum(r.frames for r in single if r.kind == "world_model")
    policy = sum(r.frames for r in single if r.kind == "policy")
    left = sum(r.frames for r in single if r.status != "done")
    lines.append(f"total env steps: {world + policy:,} (world models {world:,}, policies {policy:,}); "
                 f"{left:,} left to run")
    sequence = [r for r in runs if r.setting is not None and r.shares is None]
    if sequence:
        left = sum(r.frames for r in sequence if r.status != "done")
        rows = sum(r.setting is not None for r in runs)
        lines.append(f"sequence settings' env steps: {sum(r.frames for r in sequence):,} ({len(sequence)} runs" +
                     (f" for {rows} rows: a branched run holds several targets" if rows != len(sequence) else "") +
                     f", every task of a sequence counted); {left:,} left to run")
    return lines


def git_commit(folder: str | Path) -> str:
    """The short commit of the git checkout holding ``folder``, or ``(unknown)``."""
    try:
        return subprocess.run(["git", "-C", str(folder), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "(unknown)"


def _cells(runs: Sequence[GridRun], results: dict, columns, key: str) -> dict:
    cells: dict = {}
    for r in runs:
        if r.method in columns and r.name in results:
            cells.setdefault((r.task, r.method), []).append(results[r.name].get(key))
    return cells


def _suite_section(suite: str, srun: list[GridRun], results: dict, *, algo: str, main: list[str],
                   ablations: list[str], label, curves_dir: Path, plots: list[Path]) -> list[str]:
    """One suite's part of ``tables.md``: its tables per measure, its ablations' mask F1, its curves' links."""
    tasks = list(dict.fromkeys(r.task for r in srun))
    steps = ", ".join(sorted({f"{label(r.method, algo)}: {r.frames:,}" for r in srun if r.method in main}))
    n_seeds = len({r.seed for r in srun})
    lines = [f"## {suite} (policies: {algo.upper()}; {n_seeds} seed{'s' * (n_seeds > 1)})", "",
             f"Env steps per run: {steps}.", ""]
    for key, title, digits in MEASURES:
        for columns, heading in ((main, title), (ablations, f"Ablations (Dreamer actor): {title.lower()}")):
            cells = _cells(srun, results, columns, key)
            if columns and any(v is not None for vs in cells.values() for v in vs):
                lines += [f"### {heading}", "", markdown_table(cells, rows=tasks, columns=columns, corner="Task",
                          column_labels={m: label(m, algo) for m in columns}, digits=digits), ""]
    if ablations:
        cells = _cells(srun, results, ablations, "mask_f1")
        if any(v is not None for vs in cells.values() for v in vs):
            lines += ["### Ablations: mask F1 (kept factors against the spec's MIST factors)", "",
                      markdown_table(cells, rows=tasks, columns=ablations, corner="Task",
                                     column_labels={m: label(m, algo) for m in ablations}, digits=2), ""]
    for task in tasks:
        for columns, tag in ((main, "main"), (ablations, "ablations")):
            curves = {label(m, algo): [results[r.name]["eval_curve"] for r in srun
                                       if r.task == task and r.method == m and r.name in results]
                      for m in columns}
            curves = {k: v for k, v in curves.items() if v}
            if not curves:
                continue
            refs = [results[r.name] for r in srun if r.task == task and r.name in results]
            references = {name: mean_se(x.get(f"{name}_return") for x in refs)[0] for name in ("random", "oracle")}
            path = curves_dir / f"{suite}_{task}_{tag}.png"
            plot_learning_curves(path, curves, title=f"{suite} {task} ({tag})", references=references)
            plots.append(path)
            lines += [f"![{suite} {task} {tag}](curves/{path.name})", ""]
    return lines


def _sequence_section(srun: list[GridRun], results: dict, *, columns: list[str], labels: dict[str, str],
                      paper: dict, curves_dir: Path, plots: list[Path]) -> list[str]:
    """The sequence settings' part of ``tables.md``: one row per setting / target, one column per method and the
    paper's figure where the paper gives one (``paper[(row, key)]``: text), per measure; each row's curves."""
    rows = list(dict.fromkeys(f"{r.suite}/{r.task}" for r in srun))
    steps = "; ".join(sorted({f"{r.suite}/{r.task} {labels[r.method]}: {r.frames:,}" for r in srun}))
    n_seeds = len({r.seed for r in srun})
    lines = [f"## Sequence settings: the target task's figures ({n_seeds} seed{'s' * (n_seeds > 1)})", "",
             ("Each row is a setting's target task (skill / compositional / unseen-task generalization): the "
              "sequence methods' figures are those of the target's entry in the result's `tasks`, the from-scratch "
              f"baseline's its own run's. Env steps per run (every task of a sequence): {steps}."), ""]
    for key, title, digits in MEASURES:
        cells: dict = {}
        for r in srun:
            if r.name in results:
                cells.setdefault((f"{r.suite}/{r.task}", r.method), []).append(results[r.name].get(key))
        given = {row: paper[(row, key)] for row in rows if (row, key) in paper}
        if not any(v is not None for vs in cells.values() for v in vs) and not given:
            continue
        header = ["Setting / target", *(labels[m] for m in columns)] + (["Paper"] if given else [])
        table = ["| " + " | ".join(header) + " |", "| " + " | ".join(["---"] * len(header)) + " |"]
        for row in rows:
            line = [row, *(format_cell(cells.get((row, m), ()), digits) for m in columns)]
            table.append("| " + " | ".join(line + ([given.get(row, "")] if given else [])) + " |")
        lines += [f"### {title}", "", *table, ""]
    for row in rows:
        curves = {labels[m]: [results[r.name]["eval_curve"] for r in srun if f"{r.suite}/{r.task}" == row and
                              r.method == m and r.name in results and results[r.name].get("eval_curve")]
                  for m in columns}
        curves = {k: v for k, v in curves.items() if v}
        if not curves:
            continue
        refs = [results[r.name] for r in srun if f"{r.suite}/{r.task}" == row and r.name in results]
        references = {name: mean_se(x.get(f"{name}_return") for x in refs)[0] for name in ("random", "oracle")}
        path = curves_dir / f"sequence_{row.replace('/', '_')}.png"
        plot_learning_curves(path, curves, title=f"{row} (target task)", references=references)
        plots.append(path)
        lines += [f"![{row}](curves/{path.name})", ""]
    return lines


def write_grid_outputs(out: str | Path, runs: Sequence[GridRun], *, algos: dict[str, str], labels: dict[str, str],
                       main_columns: Sequence[str], ablation_columns: Sequence[str], title: str, intro: str,
                       sequence_columns: Sequence[str] = (), paper_figures: dict | None = None) -> dict:
    """``tables.md``, ``runs.csv`` and ``curves/*.png`` in ``out`` from every finished run of ``runs``.

    Args:
        algos: each suite's policy algorithm (``ppo`` / ``sac``), shown in the headings and labels.
        labels: each method's column label; ``{algo}`` is replaced by the suite's algorithm in capitals.
        main_columns, ablation_columns: the methods of the main and the ablation tables, in column order (the
            ones without a run are left out).
        title, intro: the heading of ``tables.md`` and the paragraph under it.
        sequence_columns: the methods of the sequence settings' table (runs with a ``setting``), in column order.
        paper_figures: the paper's figures beside that table, ``{("<setting>/<target>", measure): text}``.

    Returns ``{"tables": path, "csv": path, "plots": [paths]}``.
    """
    missing = (sorted({r.suite for r in runs if r.setting is None} - set(algos))
               + sorted({r.method for r in runs} - set(labels)))
    if missing:
        raise ValueError(f"algos / labels have no entry for: {', '.join(missing)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = {r.name: r.figures() for r in runs if r.status in ("done", "ran")}
    records = []
    for r in runs:
        res = results.get(r.name, {})
        records.append({"suite": r.suite, "task": r.task, "method": r.method, "seed": r.seed, "status": r.status,
                        "recipe": r.recipe, "run_dir": str(r.folder), "command": " ".join(r.command()[1:]),
                        **{k: res.get(k) for k in CSV_FIELDS if k in res}})
    write_csv(out / "runs.csv", records, CSV_FIELDS)

    methods = {r.method for r in runs}
    main = [m for m in main_columns if m in methods]
    ablations = [m for m in ablation_columns if m in methods]
    lines = [title, "", intro, ""]
    curves_dir = out / "curves"
    curves_dir.mkdir(exist_ok=True)
    plots: list[Path] = []
    single = [r for r in runs if r.setting is None]
    for suite in dict.fromkeys(r.suite for r in single):
        lines += _suite_section(suite, [r for r in single if r.suite == suite], results, algo=algos[suite], main=main,
                                ablations=ablations, label=lambda m, algo: labels[m].format(algo=algo.upper()),
                                curves_dir=curves_dir, plots=plots)
    sequence = [r for r in runs if r.setting is not None]
    if sequence:
        columns = [m for m in sequence_columns if m in {r.method for r in sequence}]
        lines += _sequence_section(sequence, results, columns=columns, labels=labels, paper=paper_figures or {},
                                   curves_dir=curves_dir, plots=plots)
    failed = [r for r in runs if r.status in ("failed", "skipped")]
    if failed:
        lines += ["## Runs that did not finish", ""] + [f"- {r.name}: {r.status} ({r.error})" for r in failed] + [""]
    (out / "tables.md").write_text("\n".join(lines))
    return {"tables": out / "tables.md", "csv": out / "runs.csv", "plots": plots}
