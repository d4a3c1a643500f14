"""The recipe on every simulator suite, as a user runs it (debug preset, CPU, subprocess)."""

import json
import math

import pytest
from test_recipe import run_recipe

SHORT = ("preset=debug", "env.max_episode_steps=50", "collector.num_envs=2", "eval.episodes=2",
         "eval.probe_episodes=4", "logger.backend=none", "logger.progress=false")

RUNS = [
    # dmc: slow here; the default run checks the same on a dmc run with distractors (test_dmc_with_distractors...)
    pytest.param("dmc", "cheetah-run", (), marks=[pytest.mark.dmc, pytest.mark.slow], id="dmc"),
    pytest.param("metaworld", "drawer-open", (), marks=pytest.mark.metaworld, id="metaworld"),
    pytest.param("kitchen", "mt1", ("mist.enabled=true",), marks=pytest.mark.kitchen, id="kitchen-mt1-mist"),
    pytest.param("robosuite", "lift", (), marks=[pytest.mark.robosuite, pytest.mark.slow], id="robosuite"),
]


def _check(result, suite, task, names_prefix=None):
    assert result["env"] == suite and result["task"] == task
    assert result["frames"] == 1200 and result["updates"] > 0
    assert result["oracle_return"] is None and "no oracle policy" in result["oracle_note"]
    assert result["mist_factors"] is None and result["mask_f1"] is None
    assert result["instruction"] and result["sim_errors"] == 0
    # no known reward statistic on a simulator suite: null, with the note saying why
    assert result["reward_statistic"] is None and result["statistic_r2"] is None and result["statistic_note"]
    r2 = result["factor_r2_full"]
    # nan: a factor constant on the held-out probe episodes (an object that 50 random steps never move)
    assert r2 and any(math.isfinite(v) for v in r2.values())
    assert all(math.isfinite(v) or math.isnan(v) for v in r2.values())
    row = result["r2_rows"]["full latent"]
    assert row.keys() == r2.keys() and all(a == b or (math.isnan(a) and math.isnan(b)) for a, b in
                                           zip(r2.values(), row.values()))
    if names_prefix:
        assert all(name.startswith(names_prefix) for name in r2)


@pytest.mark.parametrize("suite, task, extra", RUNS)
def test_debug_run_per_suite(tmp_path, suite, task, extra):
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, f"env={suite}", f"env.task={task}", *SHORT, *extra, f"eval.out={out}", timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    _check(result, suite, task)
    if suite == "dmc":
        assert result["success_rate"] is None
    else:
        for key in ("success_rate", "random_success_rate"):  # a fraction of the 2 evaluation episodes
            assert result[key] in (0.0, 0.5, 1.0), (key, result[key])
    if task == "mt1":
        assert list(result["subtask_success"]) == ["microwave", "kettle", "bottom burner", "light switch"]
        assert result["mist"]["enabled"] is True
        assert result["kept_factors"] == [f for f, v in result["factor_r2_masked"].items() if v >= 0.5]
    assert (tmp_path / "run" / "eval_return.png").stat().st_size > 0


def _children() -> set[int]:
    """PIDs of this process's live children (Linux ``/proc``), leaving out multiprocessing's resource tracker
    (one helper per interpreter, started on first use and kept for its lifetime)."""
    import os

    pids = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == os.getpid() and fields[0] != "Z":
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    if b"resource_tracker" not in f.read():
                        pids.add(int(entry))
    return pids


# Two runs of ``python recipes/mist_dreamer.py ...`` in one fresh interpreter, each as the script runs (as
# ``__main__``, hydra's entry point, the recipe's checks), as a hydra sweep runs its jobs in one process: one that
# trains, then one whose learner's step fails (``CheckedOptimizationStepper.step`` raising ``NonFiniteLossError``,
# which the recipe turns into exit status 1). After each, the interpreter's live child processes (``_children``)
# against those before the first; the failed run's exception is kept, so its traceback holds its frames (and so
# its envs). What it saw is printed as one JSON line.
_TWO_RUNS = """
import json, os, runpy, sys

from mist_torchrl.training import CheckedOptimizationStepper, NonFiniteLossError

recipe, out, *common = sys.argv[1:]
sys.path.insert(0, os.path.dirname(recipe))


def run(*args):
    sys.argv = [recipe, *common, *args]
    try:
        runpy.run_path(recipe, run_name="__main__")
    except SystemExit as exit_:
        return exit_
    return None


before = _children()
ok = run(f"hydra.run.dir={out}/ok", f"eval.out={out}/ok.json")
report = {"ok_exit": None if ok is None else ok.code, "ok_left": sorted(_children() - before)}


def fail(self, trainer, batch):
    raise NonFiniteLossError("injected")


CheckedOptimizationStepper.step = fail  # the learner's step (training/learner.py)
failed = run(f"hydra.run.dir={out}/failed")
cause = None if failed is None else failed.__context__
report.update(failed_exit=None if failed is None else failed.code, cause=type(cause).__name__,
              frames_kept=cause is not None and cause.__traceback__ is not None,
              failed_left=sorted(_children() - before))
print(json.dumps(report), flush=True)
for pid in {*report["ok_left"], *report["failed_left"]}:  # workers left behind: end them, or this exit waits on them
    os.kill(pid, 9)
"""


@pytest.mark.dmc
@pytest.mark.slow
def test_parallel_env_workers_do_not_outlive_a_run(tmp_path):
    """Two runs in one process (as a hydra sweep runs its jobs) with ``env.parallel=true``: every worker process a
    run started has exited when it returns, and when it fails (a failed run's traceback keeps its frames, and so its
    envs, alive)."""
    import inspect
    import os
    import subprocess
    import sys

    from conftest import ROOT

    overrides = ["env=dmc", "env.task=cartpole-swingup", "env.parallel=true", *SHORT, "collector.total_frames=600",
                 "eval.probe_episodes=2", "eval.every=0", "collector.init_random_frames=200"]
    code = inspect.getsource(_children) + _TWO_RUNS
    proc = subprocess.run([sys.executable, "-c", code, str(ROOT / "recipes" / "mist_dreamer.py"), str(tmp_path),
                           *overrides], capture_output=True, text=True, timeout=900, cwd=tmp_path,
                          env=dict(os.environ, WANDB_MODE="offline"), check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["ok_exit"] in (None, 0) and json.loads((tmp_path / "ok.json").read_text())["frames"] == 600
    assert report["ok_left"] == []
    assert report["failed_exit"] == 1 and report["cause"] == "NonFiniteLossError"  # the injected failure
    assert report["frames_kept"]  # the frames are still referenced there
    assert report["failed_left"] == []


@pytest.mark.dmc
def test_dmc_with_distractors_and_descriptor(tmp_path):
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, "env=dmc", "env.task=reacher-hard", *SHORT, "env.distractors.random_walks=1",
                      "env.distractors.controllable=1", "env.distractors.mode=mix", "env.task_descriptor=minilm",
                      f"eval.out={out}", timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    _check(result, "dmc", "reacher-hard")  # what test_debug_run_per_suite[dmc] (slow) checks, on this run
    r2 = result["factor_r2_full"]
    assert "distractor/walk0" in r2 and "distractor/ctrl0" in r2


@pytest.mark.slow
@pytest.mark.parametrize("suite, task", [
    pytest.param("dmc", "walker-walk", marks=pytest.mark.dmc, id="dmc"),
    pytest.param("metaworld", "door-open", marks=pytest.mark.metaworld, id="metaworld"),
    pytest.param("kitchen", "microwave", marks=pytest.mark.kitchen, id="kitchen"),
    pytest.param("robosuite", "probe", marks=pytest.mark.robosuite, id="robosuite-probe"),
])
def test_debug_run_per_suite_pixels(tmp_path, suite, task):
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, f"env={suite}", f"env.task={task}", "env.from_pixels=true", *SHORT,
                      f"eval.out={out}", timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _check(json.loads(out.read_text()), suite, task)


@pytest.mark.parametrize("override, expected", [
    pytest.param(("env=dmc", "env.task=cheetah-fly"), "env.task='cheetah-fly' is out of range: valid dmc tasks: ",
                 marks=pytest.mark.dmc),
    pytest.param(("env=metaworld", "env.task=door-opn"), "valid metaworld tasks: assembly, basketball",
                 marks=pytest.mark.metaworld),
    pytest.param(("env=kitchen", "env.task=oven"), "valid kitchen tasks: microwave, kettle, stove, light, cabinet, "
                 "mt1, mt2", marks=pytest.mark.kitchen),
    pytest.param(("env=robosuite", "env.task=lift", "env.probe_variant=3"), "applies to env.task=probe only",
                 marks=pytest.mark.robosuite),
    pytest.param(("env=dmc", "env.render.fast=maybe"), "env.render.fast", marks=pytest.mark.dmc),
    pytest.param(("env=dmc", "env.from_pixel=true"), "unknown config key 'env.from_pixel'", marks=pytest.mark.dmc),
    pytest.param(("env.from_pixels=true",), "unknown config key 'env.from_pixels'; valid keys at 'env': distractors"),
    pytest.param(("env.distractors.mode=blend",), "valid choices: append, mix"),
])
def test_suite_bad_input_one_line_before_compute(tmp_path, override, expected):
    proc = run_recipe(tmp_path, *override, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert not (tmp_path / "run").exists()


def test_missing_extra_is_one_line_config_error(tmp_path):
    """The recipe names the extra when the suite's simulator cannot be imported (a fresh interpreter)."""
    import os
    import subprocess
    import sys

    from conftest import ROOT

    code = ("import sys, runpy; sys.modules['dm_control'] = None; "
            f"sys.argv = ['mist_dreamer.py', 'env=dmc', 'hydra.run.dir={tmp_path / 'run'}']; "
            f"runpy.run_path({str(ROOT / 'recipes' / 'mist_dreamer.py')!r}, run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path, check=False,
                          env=dict(os.environ))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'mist-torchrl[dmc]'" in lines[0], proc.stderr


@pytest.mark.dmc
@pytest.mark.slow
def test_dmc_resume_continues(tmp_path):
    """Resuming a simulator-suite run restores models and counters and re-seeds the env."""
    ckpts = tmp_path / "ckpt"
    proc = run_recipe(tmp_path, "env=dmc", *SHORT, "checkpoint.every=600", f"checkpoint.dir={ckpts}", timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "resumed.json"
    proc = run_recipe(tmp_path, "env=dmc", *SHORT, f"resume={ckpts / 'frames_000000600'}", f"eval.out={out}",
                      timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resumed from" in proc.stdout and "at 600 frames" in proc.stdout
    result = json.loads(out.read_text())
    assert result["frames"] == 1200 and result["eval_curve"]["frames"][-1] == 1200
