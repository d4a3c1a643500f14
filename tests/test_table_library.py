"""The library behind recipes/probing_table.py and recipes/paper_tables.py, called directly: bad arguments are named
before any env step, and the grid's outputs come from result JSONs alone (no recipe run)."""

import csv
import json
import sys

import pytest

from mist_torchrl.evaluation.grid import GridRun, grid_summary, mark_existing, run_grid, write_grid_outputs
from mist_torchrl.evaluation.tables import probing_markdown
from mist_torchrl.exploration import ProbingScene, probing_table

SCENE = ProbingScene("factored/x", ("a", "b"), ("b",), ("a",), 10)


def _unused(*args, **kwargs):
    raise AssertionError("built before the arguments were checked")


def _table(methods, **overrides):
    kwargs = {"scene": SCENE, "probe_env": None, "coverage_env": None, "make_train_env": _unused,
              "make_world_model": _unused, "make_library": _unused, "make_explorer": _unused, "seed": 0,
              "frames": 400, "frames_per_batch": 200, "world_model_updates": 10, "batch_size": 4, "seq_len": 8,
              "model_lr": 1e-3, "probe_steps": 10, "fit_steps": 10, "probe_init": "uniform",
              "mist": {"candidates": 2}, "phase_frames": {"library": 200, "scoring": 100, "probing": 100}}
    return probing_table(methods, **{**kwargs, **overrides})


@pytest.mark.parametrize("methods, overrides, message", [
    (["random", "rnd"], {}, r"methods must be one of .*'plan2explore'.*got 'rnd'"),
    (["random", "random"], {}, r"each method at most once"),
    ([], {}, r"methods must be a non-empty list"),
    (["random"], {"frames": 500}, r"frames=500 must be a multiple of frames_per_batch=200"),
    (["random"], {"seq_len": 0}, r"seq_len must be an integer >= 1, got 0"),
    (["random"], {"probe_init": "box"}, r"probe_init must be one of 'env', 'uniform', got 'box'"),
    (["random"], {"mist_library": "rnd"}, r"mist_library must be one of 'diayn', 'metra', got 'rnd'"),
    (["mist"], {"mist": None}, r"need mist"),
    (["mist"], {"phase_frames": {"library": 0, "scoring": 1, "probing": 1}}, r"phase_frames must be"),
    (["plan2explore"], {"make_explorer": None}, r"need make_explorer"),
])
def test_probing_table_names_a_bad_argument_before_building_anything(methods, overrides, message):
    with pytest.raises(ValueError, match=message):
        _table(methods, **overrides)


def test_probing_scene_refuses_factors_it_does_not_have():
    with pytest.raises(ValueError, match=r"not in factor_names \(a, b\): c"):
        ProbingScene("factored/x", ("a", "b"), ("c",), ("a",), 10)
    with pytest.raises(ValueError, match=r"episode_length must be an integer >= 1, got 0"):
        ProbingScene("factored/x", ("a", "b"), ("b",), ("a",), 0)


def test_probing_markdown_layout():
    table = probing_markdown({"random": {"a": 0.5, "b": 0.25, "average": 0.375}}, ["a", "b"])
    assert table.splitlines() == ["| method | a | b | average |", "|---|---|---|---|", "| random | 0.50 | 0.25 | 0.38 |"]


def _run(tmp_path, method, seed, kind="world_model", **kwargs):
    folder = tmp_path / "runs" / method / f"seed{seed}"
    return GridRun("factored", "default", method, seed, "stub", tmp_path / "stub.py", kind, [f"seed={seed}"], folder,
                   frames=100, **kwargs)


def test_grid_run_checks_its_kind_and_a_folder_made_with_other_overrides_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"kind must be one of world_model, policy, got 'actor'"):
        _run(tmp_path, "m", 0, kind="actor")
    run = _run(tmp_path, "m", 0)
    run.folder.mkdir(parents=True)
    (run.folder / "command.json").write_text(json.dumps({"recipe": "stub", "argv": ["seed=1"]}))
    with pytest.raises(ValueError, match=r"run factored/default/m/seed0 .*other overrides \(differing: seed=0, seed=1\)"):
        mark_existing(run)
    with pytest.raises(ValueError, match=r"jobs must be an integer >= 1, got 0"):
        run_grid([run], jobs=0)


def test_grid_runs_a_script_and_writes_tables_csv_and_curves_from_its_results(tmp_path):
    """A stub recipe writes each run's result; the policy run starts only after the world model it reads."""
    script = tmp_path / "stub.py"
    script.write_text("import json, sys, pathlib\n"
                      "seed = int(sys.argv[1].split('=')[1]); out = pathlib.Path(sys.argv[2])\n"
                      "curve = {'frames': [50, 100], 'eval_return': [seed * 1.0, seed * 2.0]}\n"
                      "out.write_text(json.dumps({'eval_return': seed * 2.0, 'eval_curve': curve}))\n")
    runs = []
    for method, kind in (("wm", "world_model"), ("pol", "policy")):
        for seed in (1, 3):
            folder = tmp_path / "runs" / method / f"seed{seed}"
            reads = runs[len(runs) - 2] if kind == "policy" else None
            runs.append(GridRun("factored", "default", method, seed, "stub", script, kind,
                                [f"seed={seed}", str(folder / "result.json")], folder, frames=100, reads=reads))
    run_grid(runs, jobs=2)
    assert [r.status for r in runs] == ["ran"] * 4, [r.error for r in runs]
    assert runs[0].command()[0] == sys.executable
    paths = write_grid_outputs(tmp_path / "out", runs, algos={"factored": "ppo"},
                               labels={"wm": "World model", "pol": "{algo} policy"}, main_columns=("pol", "wm"),
                               ablation_columns=(), title="# T", intro="intro")
    tables = paths["tables"].read_text()
    assert "| Task | PPO policy | World model |" in tables
    assert "| default | 4.0 ± 2.0 | 4.0 ± 2.0 |" in tables  # seeds 1 and 3: returns 2 and 6
    assert [p.name for p in paths["plots"]] == ["factored_default_main.png"] and paths["plots"][0].stat().st_size > 0
    with open(paths["csv"]) as f:
        assert [(r["method"], r["seed"], r["eval_return"]) for r in csv.DictReader(f)] == [
            ("wm", "1", "2.0"), ("wm", "3", "6.0"), ("pol", "1", "2.0"), ("pol", "3", "6.0")]
    assert grid_summary(runs, title="t")[-1] == "total env steps: 400 (world models 200, policies 200); 400 left to run"
    with pytest.raises(ValueError, match=r"no entry for: pol"):
        write_grid_outputs(tmp_path / "out", runs, algos={"factored": "ppo"}, labels={"wm": "W"}, main_columns=(),
                           ablation_columns=(), title="# T", intro="")
