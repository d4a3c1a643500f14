"""Checkpointing the collector's episodes in flight (``mist_torchrl.training.checkpoint.collector_state``), and
finding a checkpoint that can be read."""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import StepCounter, TransformedEnv

from mist_torchrl.envs import DistractorTransform, FactoredPOMDPEnv
from mist_torchrl.training.checkpoint import (
    collector_state,
    load_checkpoint,
    load_collector_state,
    resolve_checkpoint,
    rng_state,
    set_rng_state,
)


def _collector(seed):
    env = TransformedEnv(FactoredPOMDPEnv("default", num_envs=3, seed=seed),
                         DistractorTransform(random_walks=2, oscillators=1, controllable=1, mode="mix", seed=seed))
    env.append_transform(StepCounter())
    collector = Collector(env, None, frames_per_batch=3 * 50, total_frames=-1)
    return env, collector


def test_a_restored_collector_continues_the_episodes_in_flight():
    torch.manual_seed(0)
    env, collector = _collector(seed=1)
    batches = iter(collector)
    next(batches)  # 50 steps into 200-step episodes
    saved, rng = collector_state(collector, env), rng_state(env)
    want = next(batches)
    collector.shutdown()

    env2, collector2 = _collector(seed=1)  # built as the saved one was (the mixing matrix is the seed's)
    batches2 = iter(collector2)
    next(batches2)
    next(batches2)  # moved on: its own episodes and streams
    set_rng_state(rng, env2)
    assert load_collector_state(collector2, env2, saved)
    got = next(batches2)
    collector2.shutdown()
    assert (got["step_count"][:, 0] == 50).all()  # continued, not reset
    for key in ("observation", "state_factors", "action", ("next", "reward"), ("collector", "traj_ids")):
        assert torch.equal(got[key], want[key]), key


def test_without_the_collector_state_the_episodes_start_over():
    """The check above can fail: a collector that is only re-seeded starts new episodes."""
    torch.manual_seed(0)
    env, collector = _collector(seed=1)
    batches = iter(collector)
    next(batches)
    rng = rng_state(env)
    want = next(batches)
    env2, collector2 = _collector(seed=1)
    set_rng_state(rng, env2)
    got = next(iter(collector2))
    assert (got["step_count"][:, 0] == 0).all()
    assert not torch.equal(got["state_factors"], want["state_factors"])


def test_an_env_without_sim_state_is_not_restored():
    class Opaque(FactoredPOMDPEnv):
        sim_state = None  # a simulator suite: no way to hand over its state

    env = Opaque("default", num_envs=2, seed=0)
    collector = Collector(env, None, frames_per_batch=20, total_frames=-1)
    next(iter(collector))
    assert collector_state(collector, env) is None
    assert not load_collector_state(collector, env, None)
    collector.shutdown()


def test_a_serial_env_closed_by_its_collector_is_not_restored():
    """A collector with ``total_frames`` closes its SerialEnv after the last batch, and the recipe checkpoints that
    batch: the checkpoint holds no collector state (a SerialEnv hands over none) instead of recursing in TorchRL's
    ``__getattr__`` (Kitchen runs at ``budget=small`` died there on the checkpoint at their last frame)."""
    from torchrl.envs import SerialEnv

    env = SerialEnv(2, lambda: FactoredPOMDPEnv("default", num_envs=1, seed=0))
    collector = Collector(env, None, frames_per_batch=20, total_frames=40)
    for _ in collector:
        assert collector_state(collector, env) is None
    assert env.is_closed
    assert collector_state(collector, env) is None and rng_state(env)["env"] is None
    assert not load_collector_state(collector, env, {"sim": []})


def test_a_checkpoint_that_is_missing_or_damaged_is_named(tmp_path):
    """``latest`` naming a removed checkpoint, and a ``state.pt`` torch cannot read: one message naming the file
    (the recipes turn it into their one-line refusal before any env is built)."""
    good = tmp_path / "ckpts" / "step_1"
    good.mkdir(parents=True)
    torch.save({"counters": {"frames": 1}}, good / "state.pt")
    (tmp_path / "ckpts" / "latest").write_text("step_1")
    assert resolve_checkpoint(tmp_path / "ckpts", readable=True) == good
    assert load_checkpoint(tmp_path / "ckpts")["counters"] == {"frames": 1}
    (tmp_path / "ckpts" / "latest").write_text("step_2")
    with pytest.raises(FileNotFoundError, match=r"latest' names 'step_2', which holds no state.pt"):
        resolve_checkpoint(tmp_path / "ckpts")
    (good / "state.pt").write_bytes(b"not a checkpoint")
    resolve_checkpoint(good)  # found: the file is there
    with pytest.raises(ValueError, match=r"step_1/state.pt' is not a readable checkpoint"):
        resolve_checkpoint(good, readable=True)
    with pytest.raises(ValueError, match=r"is not a readable checkpoint"):
        load_checkpoint(good)

