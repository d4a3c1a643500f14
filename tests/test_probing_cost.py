"""benchmarks/probing_cost.py (issue 11's cost target) in its quick mode: one JSON line, every figure there."""

import json
import subprocess
import sys

from conftest import ROOT

METHODS = ("random", "diayn", "metra", "metra_latent", "mist_probing", "plan2explore")


def test_probing_cost_benchmark_prints_json():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "probing_cost.py"), "--quick"],
                         capture_output=True, text=True, check=True, timeout=300)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["benchmark"] == "probing_cost" and result["env"] == "factored/probe_mass" and result["quick"]
    for name in METHODS:
        row = result[name]
        assert row["steps_per_s"] > 0 and row["env_steps_per_s"] >= row["steps_per_s"] and row["frames"] > 0
    # the latent explorer's own world model took its updates inside train_on (4 per 80-step batch at 0.05)
    assert result["metra_latent"]["latent_updates_per_batch"] == 4.0
    for name in ("diayn", "metra", "metra_latent", "plan2explore"):  # skill / SAC updates ran inside the collection
        assert result[name]["update_ms"] > 0 and result[name]["updates_per_batch"] > 0
        assert result[name]["env_steps_per_s"] > result[name]["steps_per_s"]
    sizes = result["sizes"]
    phase = sizes["mist_phase_frames"]
    assert result["mist_probing"]["frames"] == phase["scoring"] + phase["probing"]
    assert result["mist_probing"]["encoder_s"] > 0
    assert result["world_model_update_ms"] > 0 and result["world_model_updates_timed"] > 0
    assert sizes["mist_lengths"]["reveal_horizon"] == 42 and sizes["num_envs"] > 0
    assert result["torch_threads"] >= 1 and result["cores"] >= 1
