"""mist_dreamer.py's probing phase (exploration.method, exploration.fraction) on the debug preset."""

import json

import pytest
import torch
from test_recipe import run_recipe

from mist_torchrl.training.checkpoint import load_checkpoint
from mist_torchrl.training.replay import TRAJ_KEY, sequence_replay_buffer

NUM_ENVS, TOTAL, PROBING = 4, 1200, 600  # preset=debug; exploration.fraction=0.5


def run_json(tmp_path, *overrides):
    out = tmp_path / "result.json"  # no end-of-run R^2 probes: no test here reads them
    proc = run_recipe(tmp_path, "preset=debug", f"eval.out={out}", "logger.backend=none", "logger.progress=false",
                      "eval.probe_episodes=0", *overrides)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return run_json(tmp_path_factory.mktemp("plain"))


@pytest.mark.parametrize("method, skill_input", [("metra", "observation"),
                                                  pytest.param("random", "observation", marks=pytest.mark.slow),
                                                  ("mist", "observation"), ("mist", "latent")])
def test_probing_phase_fills_the_replay_buffer_and_trains_to_the_end(tmp_path, plain, method, skill_input):
    result = run_json(tmp_path, f"exploration.method={method}", "exploration.fraction=0.5",
                      f"checkpoint.every={TOTAL}", f"exploration.skills.input={skill_input}")
    assert result["exploration"] == method and result["probing_frames"] == PROBING
    if skill_input == "latent":  # the explorer's own world model trained on the library's batches
        assert result["probing_stats"]["latent_world_model_updates"] > 0
    else:
        assert "latent_world_model_updates" not in result["probing_stats"]
    assert result["probing_stats"]["frames"] == PROBING
    assert result["frames"] == TOTAL and result["replay_frames"] == TOTAL  # the probing steps count in the total
    assert result["updates"] == plain["updates"]  # the same train_ratio over the same env steps
    assert result["final_losses"] != plain["final_losses"]  # the probing data reached the learner
    assert result["final_losses"] and all(torch.isfinite(torch.tensor(v)) for v in result["final_losses"].values())
    if method in ("metra", "mist"):
        assert result["probing_stats"]["updates"] > 0  # the skill library trained during the phase
    if method == "mist":  # preset=debug: rollout_length 16 (segment_length 4); default spec: nothing hidden, h = 0;
        # scoring_split auto is in_sample on the debug preset's 4 envs (heldout needs a multiple of 4, at least 8)
        assert result["probing_stats"]["resolved"] == {"rollout_length": 16, "segment_window": 16,
                                                       "reveal_horizon": 0, "scoring": "joint",
                                                       "scoring_encoder": "fresh", "scoring_split": "in_sample"}
        assert result["probing_stats"]["scoring"] == 2 * NUM_ENVS * 16  # joint: one paired set per candidate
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
        ("exploration.method=metra exploration.fraction=0.5 exploration.skills.input=pixels",
         "exploration.skills.input='pixels' is out of range: valid choices: observation, latent"),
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
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.rollout_length=0",
         "exploration.mist.rollout_length=0 is out of range: auto (from the spec's reveal horizon) or an integer >= 1"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.rollout_length=short",
         "exploration.mist.rollout_length='short' is out of range: auto"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.rollout_length=500",
         "exploration.mist.rollout_length=500 is out of range: valid 1..200"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.segment_window=2",
         "exploration.mist.segment_window=2 is out of range: auto, null (the whole rollout) or an integer >= "
         "exploration.mist.segment_length=4"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.rollout_length=16 "
         "exploration.mist.segment_window=24",
         "exploration.mist.segment_window=24 is out of range: at most exploration.mist.rollout_length=16"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.scoring=both",
         "exploration.mist.scoring='both' is out of range: valid choices: per_factor, joint"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.scoring_split=folds",
         "exploration.mist.scoring_split='folds' is out of range: valid choices: auto, heldout, in_sample"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.scoring_split=heldout",
         "collector.num_envs=4 is out of range: exploration.mist.scoring_split=heldout needs a multiple of 4"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.scoring_encoder=mine",
         "exploration.mist.scoring_encoder='mine' is out of range: valid choices: auto, fresh, library"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.scoring_encoder=library",
         "exploration.mist.scoring_encoder='library' is out of range: needs exploration.mist.separability_weight > 0"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.scoring=per_factor "
         "exploration.mist.rollout_length=48",  # 2 candidates x 6 factors x 4 envs x 48 steps > 200
         "exploration.mist.candidates=2 is out of range: the scoring rollouts (2304 steps) exceed"),
        ("exploration.method=mist exploration.fraction=0.5 exploration.mist.rollout_length=120",  # joint: 2 x 4 x 120
         "(960 steps) exceed mist's share of the 600-step probing phase (200); lower exploration.mist.candidates / "
         "rollout_length, raise exploration.mist.probing_fraction or exploration.fraction"),
        ("exploration.method=mist exploration.fraction=0.5 env=dmc",
         "exploration.method='mist' is out of range: mist scores skills by interventions"),
    ],
)
def test_bad_exploration_input_one_line_before_compute(tmp_path, override, expected):
    proc = run_recipe(tmp_path, "preset=debug", *override.split(), timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert not (tmp_path / "run").exists()


# ``python recipes/mist_dreamer.py ...`` in a fresh interpreter, with two spies set before the recipe imports the
# library: ``exploration.explore`` records what the probing phase hands it (and collects nothing), and
# ``training.make_collector`` (the run's collection after the phase) writes that record, with the stats the phase
# returned, to ``out`` and ends the run: nothing trains.
_EXPLORE_SPY = """
import json, os, runpy, sys

from mist_torchrl import exploration, training

out, recipe, *args = sys.argv[1:]
seen, stats = {}, {}


def explore(method, env, frames, **kwargs):
    library = kwargs["library"]
    reward = getattr(library, "separability_reward", None)
    seen.update(method=method, frames=frames, mist=kwargs["mist"], separability_weight=library.separability_weight,
                separability=None if reward is None else [reward.segment_length, reward.window])
    return exploration.ExplorationData(), stats


def make_collector(*args, **kwargs):
    with open(out, "w") as f:
        json.dump({**seen, "stats": stats}, f)
    raise SystemExit(0)


exploration.explore, training.make_collector = explore, make_collector
sys.argv = [recipe, *args]
sys.path.insert(0, os.path.dirname(recipe))
runpy.run_path(recipe, run_name="__main__")
"""


@pytest.mark.parametrize(("weight", "encoder", "given", "split"), [(0.0, "fresh", "auto", "heldout"),
                                                                  (1.0, "library", "in_sample", "in_sample")])
def test_mist_phase_passes_the_lengths_from_the_reveal_horizon(tmp_path, weight, encoder, given, split):
    """exploration.method=mist with the default keys (rollout_length / segment_window auto, scoring joint,
    scoring_encoder auto) on probe_mass: the recipe's probing phase hands exploration.explore the lengths derived
    from the reveal horizon (h = 42, k = 8: rollout 2h + k = 92, window the segments after h = 48), as the probing
    table does. The default sizes (debug fixes the lengths); the recipe run, its config checked, up to its phase."""
    import os
    import subprocess
    import sys

    from conftest import ROOT

    out = tmp_path / "seen.json"
    # The recipe's checks pass: the joint scoring rollouts (3 x 8 envs x 92 steps) fit mist's share of the phase.
    args = ["device=cpu", "env.task=probe_mass", "exploration.method=mist", "exploration.fraction=0.3",
            f"exploration.mist.separability_weight={weight}", f"exploration.mist.scoring_split={given}",
            "logger.backend=none", "logger.progress=false", f"hydra.run.dir={tmp_path / 'run'}"]
    proc = subprocess.run([sys.executable, "-c", _EXPLORE_SPY, str(out), str(ROOT / "recipes" / "mist_dreamer.py"),
                           *args], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                          env=dict(os.environ, WANDB_MODE="offline"), check=False)
    assert proc.returncode == 0 and out.is_file(), proc.stderr[-3000:]
    seen = json.loads(out.read_text())
    mist, stats = seen["mist"], seen["stats"]
    assert seen["method"] == "mist" and seen["frames"] == 12000  # 0.3 of collector.total_frames=40000
    assert mist["factors"] == ["agent_x", "lift", "mass_a", "mass_b"]
    assert (mist["rollout_length"], mist["segment_window"], mist["segment_length"]) == (92, 48, 8)
    assert mist["scoring"] == "joint" and mist["scoring_encoder"] == encoder and mist["scoring_split"] == split
    assert stats["resolved"] == {"rollout_length": 92, "segment_window": 48, "reveal_horizon": 42,
                                 "scoring": "joint", "scoring_encoder": encoder, "scoring_split": split}
    assert seen["separability_weight"] == weight
    if weight > 0:  # the library's separability rounds cut the same window (mist_probing refuses a mismatch)
        assert seen["separability"] == [8, 48]


def test_mist_lengths_explicit_values_and_other_methods_off_factored(tmp_path):
    """An explicit exploration.mist.rollout_length keeps segment_window=auto at the segments after h; null is the
    whole rollout; a non-mist method on a non-factored env never resolves the mist keys (validation passes).

    The lengths as the recipe resolves them (the default exploration.mist.factors=all, segment_length=8)."""
    import importlib.util

    from mist_torchrl.envs import FactoredPOMDPEnv, load_spec
    from mist_torchrl.exploration import choose_factors, resolve_mist_lengths

    env = FactoredPOMDPEnv(load_spec("probe_mass"), num_envs=1)

    def lengths(factors="all", **kwargs):
        return resolve_mist_lengths(env, factors=choose_factors(factors, env.spec_), segment_length=8, **kwargs)

    assert lengths(rollout_length=60) == {"rollout_length": 60, "segment_window": 16, "reveal_horizon": 42}
    assert lengths(rollout_length=60, segment_window=None)["segment_window"] is None
    # nothing hidden: h = 0
    assert lengths(["agent_x"]) == {"rollout_length": 8, "segment_window": 8, "reveal_horizon": 0}
    # The recipe's checks on env=dmc exploration.method=metra: they pass (hydra's --cfg=job: the config printed, and
    # nothing run). Without dm_control, the one error is the missing simulator's, never an exploration key.
    proc = run_recipe(tmp_path, "--cfg=job", "env=dmc", "exploration.method=metra", "exploration.fraction=0.5",
                      timeout=120)
    if importlib.util.find_spec("dm_control") is None:
        assert proc.returncode == 2 and "mist-torchrl[dmc]" in proc.stderr and "exploration" not in proc.stderr
    else:
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert not (tmp_path / "run").exists()
