"""recipes/paper_tables.py: the grid runs its recipes, writes tables / CSV / curves, reuses finished runs, refuses
bad input before compute, and the paper budget's grid is the paper's (dry run); mist_torchrl.evaluation.tables' statistics."""

import csv
import json
import math
import os
import re
import statistics
import subprocess
import sys

import pytest
from conftest import ROOT
from recipe_runner import run_forked

from mist_torchrl.evaluation.tables import markdown_table, mean_curve, mean_se

RECIPE = ROOT / "recipes" / "paper_tables.py"
SMALL = ["budget.seeds=[0]", "budget.methods=[mist_wm,policy_mist,policy_observation]", "progress=false"]


def run(tmp_path, *overrides, timeout=1800, forked=True):
    """``python recipes/paper_tables.py`` with ``overrides`` in ``tmp_path``, forked from a process that imported
    the recipe already (tests/recipe_runner.py; the grid's own runs are fresh processes); ``forked=False``: a fresh
    interpreter."""
    env = dict(os.environ, WANDB_SILENT="true", WANDB_MODE="offline")
    if forked:
        return run_forked(RECIPE, *overrides, cwd=tmp_path, env=env, timeout=timeout)
    return subprocess.run([sys.executable, str(RECIPE), *overrides], capture_output=True, text=True, timeout=timeout,
                          cwd=tmp_path, env=env, check=False)


def refused(proc, message):
    """The command refused its input: exit status 2 and one ``error:`` line matching ``message``."""
    lines = proc.stderr.strip().splitlines()
    return proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and re.search(message, lines[0])


def test_mean_se_is_the_standard_error_of_the_mean():
    xs = [1.0, 4.0, 2.5, -3.0]
    mean, se, n = mean_se(xs + [None])
    assert n == 4 and mean == pytest.approx(statistics.mean(xs))
    assert se == pytest.approx(statistics.stdev(xs) / math.sqrt(4))
    assert mean_se([7.0]) == (7.0, None, 1) and mean_se([None]) == (None, None, 0)


def test_mean_curve_keeps_the_steps_every_seed_has():
    a = {"frames": [10, 20, 30], "eval_return": [1.0, 2.0, 3.0]}
    b = {"frames": [10, 20], "eval_return": [3.0, 4.0]}
    frames, means, errors = mean_curve([a, b])
    assert frames == [10, 20] and means == [2.0, 3.0]
    assert errors == [pytest.approx(1.0), pytest.approx(1.0)]  # stdev sqrt(2) / sqrt(2)


def test_markdown_table_layout():
    table = markdown_table({("t1", "a"): [1.0, 3.0], ("t2", "b"): [2.0]}, rows=["t1", "t2"], columns=["a", "b"],
                           corner="Task", column_labels={"a": "A"})
    lines = table.splitlines()
    assert lines[0] == "| Task | A | b |"
    assert lines[2] == "| t1 | 2.0 ± 1.0 | - |" and lines[3] == "| t2 | - | 2.0 |"


@pytest.mark.slow
def test_grid_runs_writes_tables_and_reuses_finished_runs(tmp_path):
    out = tmp_path / "grid"
    proc = run(tmp_path, f"out={out}", *SMALL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(out / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["method"] for r in rows} == {"mist_wm", "policy_mist", "policy_observation"}
    assert all(r["status"] == "ran" and r["eval_return"] != "" for r in rows)
    # The policy on MIST states read this grid's world model, not another one.
    wm = out / "runs/factored/default/mist_wm/seed0"
    result = json.loads((out / "runs/factored/default/policy_mist/seed0/result.json").read_text())
    assert result["world_model"].startswith(str(wm / "checkpoints"))
    tables = (out / "tables.md").read_text()
    row = next(line for line in tables.splitlines() if line.startswith("| default |"))
    assert row.count("|") == 5 and "-" not in row.split("|")[1:4]  # three filled cells
    assert "PPO on MIST states" in tables
    assert (out / "curves" / "factored_default_main.png").stat().st_size > 0
    logs = {p: p.read_text() for p in out.glob("runs/**/log.txt")}

    proc = run(tmp_path, f"out={out}", *SMALL)  # everything reused: nothing runs again
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "3 runs" in proc.stdout
    assert {p: p.read_text() for p in out.glob("runs/**/log.txt")} == logs
    with open(out / "runs.csv") as f:
        assert {r["status"] for r in csv.DictReader(f)} == {"done"}

    # The same folder with other overrides is refused, naming the run and the difference.
    changed = "budget.suites.factored.world_model=['preset=debug','optim.lr=0.002']"
    proc = run(tmp_path, f"out={out}", *SMALL, changed)
    assert refused(proc, r"mist_wm/seed0 .*other overrides.*optim.lr=0.002"), proc.stderr


def test_an_unfinished_world_model_resumes_from_its_checkpoint(tmp_path):
    """A world model's folder with a checkpoint and no result: the grid resumes it (``resume=`` its checkpoints) and
    the policy that reads it waits for it. Here the checkpoint named by ``latest`` is not there, so the resumed run
    fails at once; the policy reading it is skipped, the one that reads no world model runs."""
    out = tmp_path / "grid"
    wm = out / "runs/factored/default/mist_wm/seed0"
    (wm / "checkpoints").mkdir(parents=True)
    (wm / "checkpoints" / "latest").write_text("frames_000000600\n")
    proc = run(tmp_path, f"out={out}", *SMALL)
    assert proc.returncode == 1, proc.stderr[-3000:]  # a failed run
    with open(out / "runs.csv") as f:
        assert [(r["method"], r["status"]) for r in csv.DictReader(f)] == [
            ("mist_wm", "failed"), ("policy_mist", "skipped"), ("policy_observation", "ran")]
    assert (wm / "log.txt").read_text().splitlines()[0].endswith(f" resume={wm / 'checkpoints'}")  # resumed
    assert ("skipped: factored/default/policy_mist/seed0 (its world model factored/default/mist_wm/seed0 failed)"
            in proc.stderr)  # the policy waited for it
    # The folder the grid launched it in is its own: the same command again is not refused.
    proc = run(tmp_path, f"out={out}", *SMALL, "dry_run=true")
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.mark.parametrize("override, message", [
    ("budget.methods=[mist_wm,nope]", r"budget.methods='nope'.*valid methods: mist_wm, dreamer_v3"),
    ("budget.methods=[policy_mist]", r"reads the world models of mist_wm: add mist_wm"),
    ("budget.suites.factored.tasks=[nope]", r"run factored/nope/mist_wm: .*'nope'"),
    ("budget.suites.factored.algo=td3", r"budget.suites.factored.algo='td3'.*ppo, sac"),
    ("budget.suites.factored.world_model=['optim.lrr=1']",
     r"run factored/default/mist_wm: unknown config key 'optim.lrr'"),
    ("budget=huge", r"unknown budget 'huge'; valid choices for budget: ci, paper, small"),
    ("jobs=0", r"jobs=0"),
    ("suites=[dmc]", r"suites='dmc'.*the budget's suites: factored"),
])
def test_bad_input_is_named_before_any_run(tmp_path, override, message):
    proc = run(tmp_path, f"out={tmp_path}", override, timeout=120)
    assert refused(proc, message), proc.stderr
    assert not (tmp_path / "runs").exists()


def test_an_out_folder_that_cannot_be_made_is_named_before_any_run(tmp_path):
    (tmp_path / "a_file").write_text("")
    proc = run(tmp_path, f"out={tmp_path / 'a_file'}", "dry_run=true")
    assert refused(proc, r"out='.*a_file' is out of range: is a file; give a folder path"), proc.stderr
    proc = run(tmp_path, f"out={tmp_path / 'a_file' / 'grid'}", "dry_run=true")
    assert refused(proc, r"out='.*a_file/grid': the folder cannot be made"), proc.stderr


@pytest.mark.dmc
@pytest.mark.metaworld
@pytest.mark.robosuite
@pytest.mark.kitchen
def test_paper_budget_dry_run_is_the_papers_grid(tmp_path):
    # the single-task grid (the sequence settings' dry run is test_paper_budget_dry_run_lists_the_sequence_settings)
    proc = run(tmp_path, f"out={tmp_path}", "budget=paper", "dry_run=true", "sequences=[]", timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    printed = proc.stdout
    # Appendix "Single Task Learning": 3 DMC tasks at 1e6 steps, 8 Meta-World and 2 RoboSuite tasks at 5e6,
    # 5 Kitchen tasks at 5e4; 5 seeds; 8 methods each.
    per_method_seed = 3 * 10**6 + 8 * 5 * 10**6 + 2 * 5 * 10**6 + 5 * 5 * 10**4
    assert f"paper_tables budget=paper: {18 * 8 * 5} runs in {tmp_path}" in printed
    # every run's env steps: world models and policies
    assert f"total env steps: {per_method_seed * 8 * 5:,} (world models" in printed
    assert not (tmp_path / "runs").exists()  # nothing ran


# --------------------------------------------------------------------------- sequence settings
def test_target_figures_are_the_target_tasks_entry_of_a_sequence_result():
    from mist_torchrl.evaluation.grid import target_figures

    curve = {"frames": [300, 600], "eval_return": [1.0, 2.0]}
    result = {"tasks": [{"name": "metaworld/door-unlock", "eval_return": 9.0, "success_rate": 0.9},
                        {"name": "metaworld/drawer-open", "eval_return": 8.0, "success_rate": 0.8},
                        {"name": "metaworld/door-open", "eval_return": 2.0, "success_rate": 0.5, "eval_curve": curve}],
              "curriculum": {"mode": "disagreement", "picks": []}}
    target = target_figures(result, "metaworld/door-open")
    assert (target["eval_return"], target["success_rate"], target["eval_curve"]) == (2.0, 0.5, curve)
    single = {"eval_return": 3.0, "success_rate": 0.25}
    assert target_figures(single, None) is single  # dreamer_scratch: its own result
    with pytest.raises(ValueError, match=r"'metaworld/coffee-push' is not among the result's tasks: metaworld/door"):
        target_figures(result, "metaworld/coffee-push")


def test_sequence_table_reports_the_target_beside_the_papers_figure(tmp_path):
    from pathlib import Path

    from mist_torchrl.evaluation.grid import GridRun, write_grid_outputs

    runs = []
    for method, target, ret in (("mist_wm_prior", "metaworld/coffee-push", 0.8), ("dreamer_scratch", None, 0.2)):
        for seed, bump in ((0, 0.0), (1, 0.1)):
            folder = tmp_path / method / f"seed{seed}"
            folder.mkdir(parents=True)
            figures = {"eval_return": 10 * (ret + bump), "success_rate": ret + bump,
                       "eval_curve": {"frames": [100], "eval_return": [ret + bump]}}
            result = figures if target is None else {"tasks": [{"name": "metaworld/door-unlock", "eval_return": -1.0,
                                                               "success_rate": 0.0}, {"name": target, **figures}]}
            (folder / "result.json").write_text(json.dumps(result))
            runs.append(GridRun("unseen", "coffee-push", method, seed, "mist_dreamer", Path("x.py"), "world_model",
                                [], folder, 100, setting="unseen", target=target, status="done"))
    paths = write_grid_outputs(tmp_path / "out", runs, algos={}, labels={"mist_wm_prior": "P", "dreamer_scratch": "S"},
                               main_columns=(), ablation_columns=(), title="# t", intro="i",
                               sequence_columns=("mist_wm_prior", "dreamer_scratch"),
                               paper_figures={("unseen/coffee-push", "success_rate"): "0.89 ± 0.05"})
    tables = paths["tables"].read_text()
    assert "| unseen/coffee-push | 0.85 ± 0.05 | 0.25 ± 0.05 | 0.89 ± 0.05 |" in tables  # success rate
    assert "| unseen/coffee-push | 8.5 ± 0.5 | 2.5 ± 0.5 |" in tables  # eval return: no paper column
    with open(paths["csv"]) as f:
        assert sorted(float(r["success_rate"]) for r in csv.DictReader(f)) == pytest.approx([0.2, 0.3, 0.8, 0.9])
    assert (tmp_path / "out" / "curves" / "sequence_unseen_coffee-push.png").stat().st_size > 0


FAKE_SEQUENCE = """import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
with open(out.parent / "launches", "a") as f:
    f.write("1")
if sys.argv[2] == "fail":
    sys.exit("the run broke")
out.write_text(json.dumps({"tasks": [{"name": "src", "eval_return": 0.0}, {"name": "A", "eval_return": 1.0},
                                     {"name": "B", "eval_return": 2.0}]}))
"""


@pytest.mark.parametrize("outcome", ["ok", "fail"])
def test_a_branched_run_is_launched_once_for_the_rows_of_its_targets(tmp_path, outcome):
    """Two rows (targets A and B) of one branched sequence run: one process, each row its own target's figures; a
    failed process fails both rows with its error; a sharing row must share the folder of a launched run."""
    from mist_torchrl.evaluation.grid import GridRun, grid_summary, run_grid

    script, folder = tmp_path / "fake.py", tmp_path / "run"
    script.write_text(FAKE_SEQUENCE)
    argv = [str(folder / "result.json"), outcome]
    first = GridRun("s", "a", "m", 0, "fake", script, "world_model", argv, folder, 30, setting="s", target="A")
    second = GridRun("s", "b", "m", 0, "fake", script, "world_model", argv, folder, 30, setting="s", target="B",
                     shares=first)
    assert "(1 runs for 2 rows" in grid_summary([first, second], title="t")[-1]
    run_grid([first, second])
    assert (folder / "launches").read_text() == "1"
    if outcome == "ok":
        assert first.status == second.status == "ran"
        assert (first.figures()["eval_return"], second.figures()["eval_return"]) == (1.0, 2.0)
    else:
        assert first.status == second.status == "failed" and "the run broke" in second.error
    with pytest.raises(ValueError, match="must be a launched run with the same folder"):
        GridRun("s", "b", "m", 0, "fake", script, "world_model", argv, tmp_path / "other", 30, shares=first)


@pytest.mark.metaworld
@pytest.mark.robosuite
@pytest.mark.kitchen
def test_paper_budget_dry_run_lists_the_sequence_settings(tmp_path):
    proc = run(tmp_path, f"out={tmp_path}", "budget=paper", "dry_run=true", "suites=[]", timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # 5 settings, 6 targets, 4 methods, 5 seeds: 120 rows; the compositional setting's two targets share one
    # branched run of each sequence method but dreamer_scratch (3 methods x 5 seeds fewer processes)
    assert f"paper_tables budget=paper: 0 runs in {tmp_path} and {6 * 4 * 5 - 3 * 5} runs of sequence settings" in \
        proc.stdout
    assert f"({6 * 4 * 5 - 3 * 5} runs for {6 * 4 * 5} rows: a branched run holds several targets" in proc.stdout
    lines = proc.stdout.splitlines()[2:-3]  # less the header, the totals and the commands.json line
    rows = {tuple(line.split()[:3]): line.split()[-2] for line in lines}
    branched = f"{4 * 5_000_000 + 2 * 230_000:,}"  # the sources once, then each target
    assert rows[("metaworld_compositional", "door-open", "mist_wm_prior")] == branched
    assert rows[("metaworld_compositional", "drawer-close", "mist_wm_prior")] == branched
    assert rows[("metaworld_compositional", "drawer-close", "dreamer_scratch")] == "230,000"
    assert rows[("robosuite_stack", "stack", "wo_curriculum")] == f"{2 * 5_000_000 + 1_000_000:,}"
    assert {k[0] for k in rows} == {"robosuite_stack", "kitchen_mt1", "kitchen_mt2", "metaworld_compositional",
                                    "metaworld_unseen"}
    sources = "metaworld/door-unlock,metaworld/drawer-open,metaworld/faucet-close,metaworld/handle-pull"
    commands = json.loads((tmp_path / "commands.json").read_text())  # the dry run's every command
    argv = {c["method"]: c["argv"] for c in commands if c["seed"] == 0 and c["suite"] == "metaworld_unseen"}
    prior = argv["mist_wm_prior"]
    assert f"sequence.tasks=[{sources},metaworld/coffee-push]" in prior
    assert {"sequence.prior=true", "sequence.targets=1", "sequence.curriculum=disagreement", "mist.enabled=true",
            "collector.total_frames=5000000", "sequence.target_frames=230000"} <= set(prior)
    assert {"sequence.curriculum=fixed", "mist.enabled=false", "sequence.grow=0"} <= set(argv["dreamer_finetune"])
    assert "sequence.curriculum=random" in argv["wo_curriculum"]
    assert argv["wo_curriculum"].index("sequence.curriculum=random") > argv["wo_curriculum"].index(
        "sequence.curriculum=disagreement")  # the method's curriculum wins
    compositional = [c for c in commands if c["seed"] == 0 and c["suite"] == "metaworld_compositional"]
    prior = [c for c in compositional if c["method"] == "mist_wm_prior"]
    assert len(prior) == 1 and prior[0]["task"] == "door-open,drawer-close"  # one process for both targets
    assert {f"sequence.tasks=[{sources},metaworld/door-open,metaworld/drawer-close]", "sequence.targets=2",
            "sequence.branch=true"} <= set(prior[0]["argv"])
    assert sorted(c["task"] for c in compositional if c["method"] == "dreamer_scratch") == ["door-open",
                                                                                           "drawer-close"]
    scratch = argv["dreamer_scratch"]
    assert {"env=metaworld", "env.task=coffee-push", "mist.enabled=false", "collector.total_frames=230000"} <= \
        set(scratch) and not any(a.startswith("sequence.tasks") for a in scratch)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("override, message", [
    ("budget.sequences.move.targets=[metaworld/no-such-task]",
     r"budget.sequences.move.targets='metaworld/no-such-task'.*unknown metaworld task 'no-such-task'"),
    ("budget.sequences.move.sources=[nosuite/lift]", r"budget.sequences.move.sources: .*'nosuite/lift' is not a task"),
    ("budget.sequences.move.curriculum=greedy", r"budget.sequences.move.curriculum='greedy'.*fixed, random"),
    ("sequences=[nope]", r"sequences='nope'.*the budget's sequence settings: move"),
])
def test_a_bad_sequence_setting_is_named_before_any_run(tmp_path, override, message):
    proc = run(tmp_path, f"out={tmp_path}", override, timeout=120)
    assert refused(proc, message), proc.stderr
    assert not (tmp_path / "runs").exists()


def test_ci_sequence_setting_runs_reports_the_target_and_is_reused(tmp_path):
    """budget=ci's sequence setting "move" at its debug sizes with two of its methods (the prior run and the scratch
    baseline), one source, 200 env steps a task: the target's figures reach runs.csv and tables.md, the curve is
    drawn; the same command again reuses both runs."""
    out = tmp_path / "grid"
    args = [f"out={out}", "suites=[]", "budget.methods=[mist_wm_prior,dreamer_scratch]", "progress=false",
            "budget.sequences.move.sources=[seq_move_1]",
            "budget.sequences.move.frames=200", "budget.sequences.move.target_frames=200",
            ("budget.sequences.move.world_model=['preset=debug','eval.every=200','eval.probe_episodes=0',"
             "'sequence.grow=4','collector.init_random_frames=100','collector.frames_per_batch=100']")]
    proc = run(tmp_path, *args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(out / "runs.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"mist_wm_prior", "dreamer_scratch"} and all(r["status"] == "ran" for r in rows.values())
    result = json.loads((out / "runs/sequences/move/seq_move_3/mist_wm_prior/seed0/result.json").read_text())
    assert result["tasks"][-1]["name"] == "seq_move_3"  # the target entered last
    assert float(rows["mist_wm_prior"]["eval_return"]) == pytest.approx(result["tasks"][-1]["eval_return"])
    assert "| move/seq_move_3 |" in (out / "tables.md").read_text()
    assert (out / "curves" / "sequence_move_seq_move_3.png").stat().st_size > 0
    proc = run(tmp_path, *args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(out / "runs.csv") as f:
        assert {r["status"] for r in csv.DictReader(f)} == {"done"}
