"""mist_dreamer.py's probing phase (exploration.method, exploration.fraction) on the debug preset."""

import json

import pytest
import torch
from test_recipe import run_recipe

from mist_torchrl.checkpoint import load_checkpoint
from mist_torchrl.replay import TRAJ_KEY, sequence_replay_buffer

NUM_ENVS, TOTAL, PROBING = 4, 1200, 600  # preset=debug; exploration.fraction=0.5


def run_json(tmp_path, *overrides):
    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, "preset=debug", f"eval.out={out}", "logger.backend=none", "logger.progress=false",
                      *overrides)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return run_json(tmp_path_factory.mktemp("plain"))


@pytest.mark.parametrize("method", ["metra", "random"])
def test_probing_phase_fills_the_replay_buffer_and_trains_to_the_end(tmp_path, plain, method):
    result = run_json(tmp_path, f"exploration.method={method}", "exploration.fraction=0.5",
                      f"checkpoint.every={TOTAL}")
    assert result["exploration"] == method and result["probing_frames"] == PROBING
    assert result["probing_stats"]["frames"] == PROBING
    assert result["frames"] == TOTAL and result["replay_frames"] == TOTAL  # the probing steps count in the total
    assert result["updates"] == plain["updates"]  # the same train_ratio over the same env steps
    assert result["final_losses"] != plain["final_losses"]  # the probing data reached the learner
    assert result["final_losses"] and all(torch.isfinite(torch.tensor(v)) for v in result["final_losses"].values())
    if method == "metra":
        assert result["probing_stats"]["updates"] > 0  # the skill library trained during the phase
    # The stored buffer (its storage is [time, num_envs]: each env's row written along time): the probing steps
    # first in every row, their trajectories never joined to a later one (every probing id below every later id).
    rb = sequence_replay_buffer(size=5000, batch_size=4, seq_len=16)
    load_checkpoint(result["checkpoint"], rb)
    stored = rb.storage[:]
    assert tuple(stored.shape) == (TOTAL // NUM_ENVS, NUM_ENVS)
    ids = stored.get(TRAJ_KEY)
    steps = PROBING // NUM_ENVS
    assert ids[:steps].max() < ids[steps:].min()


def test_none_leaves_the_run_unchanged(tmp_path, plain):
    result = run_json(tmp_path, "exploration.method=none", "exploration.fraction=0.5")
    assert result["probing_frames"] == 0 and result["probing_stats"] is None
    for key in ("final_losses", "eval_return", "updates", "loss_curve"):
        assert result[key] == plain[key], key


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("exploration.method=rnd", "exploration.method='rnd' is out of range: valid choices: none, random, diayn, "
         "metra, mist, plan2explore, curious_replay"),
        ("exploration.fraction=1.0", "exploration.fraction=1.0 is out of range: must be a number in [0, 1)"),
        ("exploration.fraction=-0.1", "exploration.fraction=-0.1 is out of range"),
        ("exploration.method=metra exploration.fraction=0.1",
         "exploration.fraction=0.1 is out of range: leaves no collector batch"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.factors=[mass]",
         "exploration.mist.factors='mass' is out of range: unknown factor"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.separability_weight=-1",
         "exploration.mist.separability_weight=-1 is out of range: must be a number in [0.0, inf]"),
        ("exploration.method=diayn exploration.fraction=0.5 exploration.skills.dim=1",
         "exploration.skills.dim=1 is out of range"),
        ("exploration.method=metra exploration.fraction=0.5 env.task=pixels",
         "exploration.method='metra' is out of range: the exploration networks read the state observation"),
    ],
)
def test_bad_exploration_input_one_line_before_compute(tmp_path, override, expected):
    proc = run_recipe(tmp_path, "preset=debug", *override.split(), timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert not (tmp_path / "run").exists()
