"""The probing table's generic-exploration baselines: Plan2Explore's ensemble disagreement and Curious Replay's
loss-prioritised sequence replay (mist_torchrl.exploration.ensemble / .curious_replay)."""

import sys
from importlib import resources

import pytest
import torch
import yaml
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from mist_torchrl.envs import FactoredPOMDPEnv
from mist_torchrl.exploration import (
    DisagreementRewardTransform,
    EnsembleLoss,
    EnsembleMLP,
    disagreement,
    prioritized_sequence_replay_buffer,
)
from mist_torchrl.training.replay import TRAJ_KEY


def _factored_env(num_envs=2):
    spec = yaml.safe_load((resources.files("mist_torchrl.envs") / "specs" / "default.yaml").read_text())
    return FactoredPOMDPEnv(spec, num_envs=num_envs, seed=0)


# ------------------------------------------------------------------------------------------------ ensemble
@pytest.mark.parametrize("depth", [0, 2])
def test_vectorised_ensemble_equals_its_members_one_by_one(depth):
    torch.manual_seed(0)
    ens = EnsembleMLP(in_dim=7, out_dim=3, members=4, hidden=16, depth=depth)
    x = torch.randn(5, 6, 7)
    out = ens(x)
    assert out.shape == (4, 5, 6, 3)
    for k in range(4):
        torch.testing.assert_close(out[k], ens.member(k)(x), rtol=1e-5, atol=1e-6)
    per = torch.randn(4, 9, 7)  # one input per member
    out = ens(per, per_member=True)
    for k in range(4):
        torch.testing.assert_close(out[k], ens.member(k)(per[k]), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(out[0], out[1])  # independently initialised members


def test_disagreement_is_zero_for_identical_members_and_grows_with_spread():
    torch.manual_seed(0)
    base = torch.randn(1, 10, 4)
    assert disagreement(base.expand(5, 10, 4)).abs().max() < 1e-12
    ens = EnsembleMLP(in_dim=4, out_dim=4, members=5, hidden=8, depth=1)
    with torch.no_grad():
        for p in (*ens.weights, *ens.biases):
            p.copy_(p[:1].expand_as(p))  # every member a copy of member 0
    assert disagreement(ens(torch.randn(10, 4))).abs().max() < 1e-10
    noise = torch.randn(5, 10, 4)
    spreads = [disagreement(base + s * noise).mean().item() for s in (0.1, 0.5, 2.0)]
    assert spreads[0] < spreads[1] < spreads[2]
    # population variance over members, averaged over output dims
    torch.testing.assert_close(disagreement(base + noise), (base + noise).var(0, unbiased=False).mean(-1))


def test_ensemble_disagreement_is_low_on_training_inputs_and_high_far_away():
    torch.manual_seed(0)
    ens = EnsembleMLP(in_dim=2, out_dim=1, members=5, hidden=64, depth=2)
    loss = EnsembleLoss(ens, in_keys=["x"], target_key="y")
    optimizer = torch.optim.Adam(ens.parameters(), lr=3e-3)
    x = torch.rand(512, 2) * 2 - 1  # the training inputs: [-1, 1]^2
    batch = TensorDict({"x": x, "y": torch.sin(3 * x[:, :1]) * x[:, 1:]}, [512])
    first = loss(batch)["disagreement"].item()
    for _ in range(600):
        out = loss(batch)
        optimizer.zero_grad()
        out["loss_ensemble"].backward()
        optimizer.step()
    assert out["ensemble_mse"] < 0.01
    with torch.no_grad():
        inside = disagreement(ens(x)).mean().item()
        far = disagreement(ens(torch.rand(512, 2) * 2 + 4)).mean().item()  # [4, 6]^2
    print(f"disagreement: before fit {first:.4g}, training inputs {inside:.4g}, far OOD {far:.4g}")
    assert far > 10 * inside


def test_disagreement_reward_transform_specs_and_shared_ensemble():
    base = _factored_env()
    obs_dim = int(base.observation_spec["observation"].shape[-1])
    act_dim = int(base.action_spec.shape[-1])
    ens = EnsembleMLP(in_dim=obs_dim + act_dim, out_dim=obs_dim, members=3, hidden=16, depth=1)
    transform = DisagreementRewardTransform(ens)
    env = TransformedEnv(base, transform)
    check_env_specs(env)
    roll = env.rollout(4)
    reward = roll["next", "intrinsic_reward"]
    assert reward.shape == (2, 4, 1) and bool((reward >= 0).all())
    expected = disagreement(ens(torch.cat([roll["observation"], roll["action"]], -1))).unsqueeze(-1)
    torch.testing.assert_close(reward, expected)
    assert transform.ensemble is ens and EnsembleLoss(ens).ensemble is ens  # shared, not copied
    with torch.no_grad():  # the loss's update is what the transform reads next (relabel)
        for p in (*ens.weights, *ens.biases):
            p.copy_(p[:1].expand_as(p))
    relabelled = transform(roll.clone())["next", "intrinsic_reward"]
    assert relabelled.abs().max() < 1e-10 < reward.abs().max()


# ------------------------------------------------------------------------------------------ curious replay
def test_prioritised_buffer_samples_the_high_priority_sequence_far_more_often():
    rows, steps, seq_len = 4, 50, 5
    rb = prioritized_sequence_replay_buffer(size=rows * steps, batch_size=8, seq_len=seq_len, alpha=1.0)
    for half in range(2):  # two collector batches [num_envs, time]; one trajectory per row
        t = torch.arange(half * 25, half * 25 + 25)
        rb.extend(TensorDict({TRAJ_KEY: torch.arange(rows)[:, None].expand(rows, 25).clone(),
                              "t": t.expand(rows, 25).clone(),
                              "row": torch.arange(rows)[:, None].expand(rows, 25).clone()}, [rows, 25]))
    # the storage is [time, rows]: priorities are set per (time, row) start point
    every = torch.stack(torch.meshgrid(torch.arange(steps), torch.arange(rows), indexing="ij"), -1).reshape(-1, 2)
    rb.update_priority(every, torch.full((rows * steps,), 0.01))
    rb.update_priority(torch.tensor([[10, 2], [30, 1]]), torch.tensor([10.0, 0.01]))
    torch.manual_seed(0)
    high = low = total = 0
    for _ in range(100):
        s = rb.sample().reshape(8, seq_len)
        assert bool((s["row"] == s["row"][:, :1]).all()) and bool((s["t"].diff(dim=1) == 1).all())
        start = (s["t"][:, 0], s["row"][:, 0])
        high += int(((start[0] == 10) & (start[1] == 2)).sum())
        low += int(((start[0] == 30) & (start[1] == 1)).sum())
        total += 8
    print(f"sequence at priority 10: {high}/{total}; at priority 0.01: {low}/{total}")
    assert high / total > 0.6 and low / total < 0.02


def test_curious_replay_weights_count_visits_and_loss():
    """Never-replayed starts weigh c; a replayed start weighs c * beta^visits + (loss + eps)^alpha."""
    from mist_torchrl.exploration.curious_replay import _PrioritizedSequences

    c, beta, alpha, eps = 100.0, 0.5, 0.7, 1e-6
    rb = prioritized_sequence_replay_buffer(size=4 * 20, batch_size=2, seq_len=4, alpha=alpha, eps=eps,
                                            initial_priority=c ** (1 / alpha) - eps)
    rb.extend(TensorDict({TRAJ_KEY: torch.arange(4)[:, None].expand(4, 20).clone()}, [4, 20]))
    replay = _PrioritizedSequences(rb, 4, count_bonus=c, count_decay=beta)
    tree = rb.sampler._sum_tree
    assert float(tree[0]) == pytest.approx(c, rel=1e-5)
    replay.sample()
    starts = replay.starts.clone()
    flat = [int(t) * 4 + int(r) for t, r in starts]
    replay.set_priorities(torch.tensor([2.0, 3.0]))
    expected = [c * beta + (loss + eps) ** alpha for loss in (2.0, 3.0)]
    if flat[0] == flat[1]:  # the same start drawn twice: two visits, the last loss written
        expected = [c * beta ** 2 + (3.0 + eps) ** alpha] * 2
    assert [float(tree[i]) for i in flat] == pytest.approx(expected, rel=1e-4)
    untouched = [i for i in range(80) if i not in flat and float(tree[i]) > 0]
    assert untouched and all(float(tree[i]) == pytest.approx(c, rel=1e-5) for i in untouched)


def test_prioritised_buffer_uses_torchrls_compiled_segment_trees():
    """The project's torch pin loads TorchRL's extension: the sampler's trees are TorchRL's C++ trees."""
    import torchrl._torchrl as ext

    rb = prioritized_sequence_replay_buffer(size=40, batch_size=2, seq_len=4)
    assert type(rb.sampler._sum_tree) is ext.SumSegmentTreeFp32
    assert type(rb.sampler._min_tree) is ext.MinSegmentTreeFp32


def test_missing_torchrl_extension_fails_loudly_naming_the_torch_pin(monkeypatch):
    """Where torchrl._torchrl does not load, building the buffer (or the adapter, before it builds anything)
    raises an error naming the fix, instead of TorchRL's bare "SumSegmentTreeFp32 is not available"."""
    from torchrl.data.replay_buffers.samplers import prioritized

    from mist_torchrl.exploration import CuriousReplayAdapter
    from mist_torchrl.exploration.curious_replay import SegmentTreesUnavailableError

    monkeypatch.setattr(prioritized, "SumSegmentTreeFp32", None)
    with pytest.raises(SegmentTreesUnavailableError, match=r"torchrl\._torchrl.*pip install torch==2\.14\.1"):
        prioritized_sequence_replay_buffer(size=40, batch_size=2, seq_len=4)
    monkeypatch.setitem(sys.modules, "torchrl._torchrl", None)  # as where the .so fails on undefined symbols
    with pytest.raises(SegmentTreesUnavailableError, match=r"import torchrl\._torchrl failed.*torch==2\.14\.1"):
        prioritized_sequence_replay_buffer(size=40, batch_size=2, seq_len=4)
    with pytest.raises(SegmentTreesUnavailableError, match=r"pip install torch==2\.14\.1"):
        CuriousReplayAdapter(None)  # the check comes first: no world model is needed to reach it
