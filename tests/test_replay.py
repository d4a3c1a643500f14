"""The sequence replay buffer with pixel frames stored once (``SharedFrames``) and in memmap files.

A sampled batch must be the one the plain buffer (``pixels`` and ``("next", "pixels")`` both stored)
gives for the same stored data and the same sampler seed: across episode ends, storage wrap-around,
the frame ring's growth and a ``dumps`` / ``loads`` round trip.
"""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import StepCounter

from mist_torchrl import keys
from mist_torchrl.envs import make_env
from mist_torchrl.training.replay import SharedFrames, sequence_replay_buffer

STORED = [keys.PIXELS, ("next", keys.PIXELS), keys.ACTION, keys.IS_INIT, ("next", keys.REWARD), ("next", "done"),
          ("next", "terminated"), ("next", keys.STATE_FACTORS), ("collector", "traj_ids")]


def _batches(frames: int, *, num_envs: int = 2, max_steps: int = 23):
    env = make_env("factored", task="pixels", num_envs=num_envs, seed=0, transforms=[StepCounter(max_steps=max_steps)])
    collector = Collector(env, None, frames_per_batch=20 * num_envs, total_frames=frames)
    out = [data.select(*STORED) for data in collector]
    collector.shutdown()
    return out


def _same(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


def _filled(batches, **kwargs):
    plain = sequence_replay_buffer(size=120, batch_size=6, seq_len=8)
    shared = sequence_replay_buffer(size=120, batch_size=6, seq_len=8, shared_obs_key=keys.PIXELS, **kwargs)
    for data in batches:
        plain.extend(data)
        shared.extend(data)
    return plain, shared


def _assert_samples_equal(plain, shared, draws: int = 6):
    for seed in range(draws):
        torch.manual_seed(seed)
        a = plain.sample()
        torch.manual_seed(seed)
        b = shared.sample()
        _same(a, b)


def test_factored_pixels_env_has_episode_ends():
    batches = _batches(400)
    data = torch.cat(batches, dim=1)
    assert data["next", "done"].sum() >= 4 and data[keys.PIXELS].dtype == torch.uint8
    # the redundancy SharedFrames removes: next pixels are the following step's pixels within an episode
    cont = ~data["next", "done"].squeeze(-1)[:, :-1]
    assert torch.equal(data["next", keys.PIXELS][:, :-1][cont], data[keys.PIXELS][:, 1:][cont])


def test_samples_equal_the_plain_buffer_across_episodes_and_wrap_around():
    plain, shared = _filled(_batches(400), episode_length=23)  # 200 steps per env row into 60-step rows
    _assert_samples_equal(plain, shared)
    transform = shared._transform[0]
    assert isinstance(transform, SharedFrames)
    assert keys.PIXELS not in shared.storage[:].keys()  # noqa: SIM118 (tensordict membership goes through keys())
    rows = 120 // 2
    assert transform.capacity < 2 * rows  # fewer frames than two per step


def test_ring_grows_when_more_episodes_are_stored_than_expected():
    plain, shared = _filled(_batches(400, max_steps=9), episode_length=10_000)  # 4 spare frames, then growth
    transform = shared._transform[0]
    assert transform.capacity > 60 + 4
    _assert_samples_equal(plain, shared)


def test_dumps_loads_round_trip_and_memmap_files(tmp_path):
    batches = _batches(240)
    run = tmp_path / "run"
    plain, shared = _filled(batches, episode_length=23, memmap_dir=run / "replay_memmap")
    frame_files = list((run / "replay_memmap" / "frames").glob("*.memmap"))
    storage_files = list((run / "replay_memmap" / "storage").rglob("*.memmap"))
    assert frame_files and storage_files
    assert frame_files[0].stat().st_size == shared._transform[0].frames.numel()  # uint8 frames, one byte each
    shared.dumps(tmp_path / "ckpt")
    again = sequence_replay_buffer(size=120, batch_size=6, seq_len=8, shared_obs_key=keys.PIXELS, episode_length=23,
                                   memmap_dir=tmp_path / "other")
    again.loads(tmp_path / "ckpt")
    _assert_samples_equal(plain, again)
    # and the loaded buffer keeps going
    more = _batches(80)
    for data in more:
        traj = data["collector", "traj_ids"] + 1000
        data.set(("collector", "traj_ids"), traj)
        plain.extend(data)
        again.extend(data)
    _assert_samples_equal(plain, again)


def test_refuses_other_layouts():
    rb = sequence_replay_buffer(size=40, batch_size=1, seq_len=2, shared_obs_key=keys.PIXELS)
    flat = TensorDict({keys.PIXELS: torch.zeros(4, 3, 8, 8, dtype=torch.uint8)}, [4])
    with pytest.raises(ValueError, match=r"\[num_envs, time\]"):
        rb.extend(flat)


def test_recipe_pixel_run_is_unchanged_and_writes_memmap_files_in_its_folder(tmp_path):
    """The pixel debug run with frames stored twice in RAM and once in memmap files: the same result."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    recipe = Path(__file__).resolve().parents[1] / "recipes" / "mist_dreamer.py"
    results = {}
    for name, extra in (("plain", ["replay_buffer.pixels_once=false"]),
                        ("once", ["replay_buffer.pixels_once=true", "replay_buffer.memmap=true"])):
        out = tmp_path / f"{name}.json"
        proc = subprocess.run(
            [sys.executable, str(recipe), "preset=debug", "env.task=pixels", "collector.total_frames=600",
             "eval.every=0", "eval.probe_episodes=0", "checkpoint.every=400", "logger.backend=none",
             "logger.progress=false", f"hydra.run.dir={tmp_path / name}", f"eval.out={out}", *extra],
            capture_output=True, text=True, timeout=400, cwd=tmp_path, env=dict(os.environ, WANDB_MODE="offline"),
            check=False)
        assert proc.returncode == 0, proc.stderr[-3000:]
        results[name] = json.loads(out.read_text())
    assert results["plain"]["updates"] > 0 and results["plain"]["final_losses"]  # the learner read the stored frames
    for key in ("final_losses", "eval_return", "loss_curve", "updates"):
        assert results["plain"][key] == results["once"][key], key
    assert not (tmp_path / "plain" / "replay_memmap").exists()
    assert list((tmp_path / "once" / "replay_memmap" / "frames").glob("*.memmap"))
    assert list((tmp_path / "once" / "replay_memmap" / "storage").rglob("*.memmap"))


@pytest.mark.parametrize("key", ["replay_buffer.memmap", "replay_buffer.pixels_once"])
def test_bad_switch_named_before_compute(tmp_path, key):
    from test_recipe import run_recipe

    proc = run_recipe(tmp_path, f"{key}=maybe", timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and f"{key}='maybe' is out of range: valid choices: true, false" in lines[0]
    assert not (tmp_path / "run").exists()  # nothing ran
