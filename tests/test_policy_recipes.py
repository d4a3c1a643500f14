"""PPO and SAC on MIST states (recipes/mist_ppo.py, recipes/mist_sac.py) as a user runs them: debug preset."""

import json
import os
import subprocess
import sys

import pytest
import torch
from conftest import ROOT
from recipe_runner import run_forked

RECIPES = ROOT / "recipes"


def run(recipe, tmp_path, *overrides, timeout=300, forked=True):
    tmp_path.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, WANDB_SILENT="true", WANDB_MODE="offline")
    args = [f"hydra.run.dir={tmp_path / 'run'}", *overrides]
    if forked:  # from a process that imported the recipe (tests/recipe_runner.py); False: a fresh interpreter
        return run_forked(RECIPES / recipe, *args, cwd=tmp_path, env=env, timeout=timeout)
    return subprocess.run([sys.executable, str(RECIPES / recipe), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=tmp_path, env=env)


@pytest.fixture(scope="module")
def world_model(debug_run):
    """A debug-size MIST-WM checkpoint from mist_dreamer.py (the session's shared debug run, conftest.py)."""
    return debug_run[0] / "ckpt"


@pytest.mark.parametrize("recipe", ["mist_ppo.py", "mist_sac.py"])
def test_policy_recipe_debug_on_every_input(tmp_path, world_model, recipe):
    results = {}
    for policy_input in ("observation", "mist", "latent"):
        out = tmp_path / f"{policy_input}.json"
        extra = [] if policy_input == "observation" else [f"policy.world_model={world_model}"]
        proc = run(recipe, tmp_path / policy_input, "preset=debug", f"policy.input={policy_input}", *extra,
                   f"eval.out={out}", "logger.backend=csv")
        assert proc.returncode == 0, proc.stderr[-3000:]
        results[policy_input] = r = json.loads(out.read_text())
        assert r["policy_input"] == policy_input and r["frames"] == 1024 and r["updates"] > 0
        assert (r["world_model"] is None) == (policy_input == "observation")
        assert r["eval_curve"]["frames"][-1] == 1024 and len(r["eval_curve"]["frames"]) == 2
        assert r["oracle_return"] > r["random_return"]
        assert (tmp_path / policy_input / "run" / "eval_return.png").stat().st_size > 0
    # The transform draws no random numbers: the seeded random reference is the same with it and without it.
    assert results["mist"]["random_return"] == results["observation"]["random_return"]
    assert results["latent"]["random_return"] == results["observation"]["random_return"]


@pytest.mark.parametrize("recipe", ["mist_ppo.py", "mist_sac.py"])
@pytest.mark.parametrize("override, expected", [
    ("policy.input=mist", "policy.input=mist reads a trained world model: set policy.world_model="),
    ("policy.input=pixels", "policy.input='pixels' is out of range: valid choices: mist, latent, observation"),
    ("policy.world_model=/no/such/ckpt", "policy.world_model: '/no/such/ckpt' is neither a checkpoint"),
    ("env.task=pixels policy.input=observation", "pixel observations need policy.input=mist or latent"),
    ("policy.input=observation collector.frames_per_batch=101", "collector.frames_per_batch=101 is out of range: must be a multiple of"),
    ("env=atari", "valid choices for env: dmc, factored, kitchen, metaworld, robosuite"),
    ("policy.num_celss=3", "unknown config key 'policy.num_celss'"),
    ("policy.input=observation adapt.enabled=true", "policy.input=observation reads no world model to adapt"),
    ("policy.input=observation adapt.model_lr=0", "adapt.model_lr=0 is out of range"),
])
def test_policy_recipe_bad_input_one_line_before_compute(tmp_path, recipe, override, expected):
    proc = run(recipe, tmp_path, *override.split(), timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], proc.stderr


@pytest.mark.parametrize("recipe", ["mist_ppo.py", "mist_sac.py"])
def test_adaptation_keeps_training_the_world_model(tmp_path, world_model, recipe):
    """adapt.enabled=true: world-model (and mask) updates on every collected batch, logged with the policy's."""
    out = tmp_path / "adapt.json"
    proc = run(recipe, tmp_path, "preset=debug", f"policy.world_model={world_model}", "adapt.enabled=true",
               "adapt.seq_len=8", f"eval.out={out}", "logger.backend=none")
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["adapted_world_model"] is True and r["adapt_updates"] > 0
    assert {"adapt_loss_model_reco", "adapt_loss_mist_sufficiency"} <= set(r["final_losses"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("recipe", ["mist_ppo.py", "mist_sac.py"])
def test_policy_recipe_on_cuda(tmp_path, world_model, recipe):
    """device=cuda: the world model, the MIST-state transform, the policy and adaptation on the GPU, the env on CPU."""
    out = tmp_path / "cuda.json"
    proc = run(recipe, tmp_path, "preset=debug", "device=cuda", f"policy.world_model={world_model}",
               "adapt.enabled=true", "adapt.seq_len=8", f"eval.out={out}", "logger.backend=none")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(out.read_text())["adapt_updates"] > 0


def test_ppo_learns_the_default_task_in_a_ci_budget(tmp_path):
    """The learning check CI runs: PPO on raw observations, 20,480 env steps (about a minute on 2 cores),
    must close at least 30% of the random-to-oracle gap. Measured at seeds 0, 1, 2 (RESULTS.md, "Policies
    on MIST states"), every one well above the bar: a broken loss, advantage or normalisation stays near 0."""
    out = tmp_path / "result.json"
    proc = run("mist_ppo.py", tmp_path, "policy.input=observation", "collector.total_frames=20480", "eval.every=0",
               f"eval.out={out}", "logger.backend=none", "logger.progress=false", timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["frames"] == 20480
    assert result["normalized_return"] >= 0.3, result
