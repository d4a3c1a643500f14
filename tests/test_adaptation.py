"""WorldModelAdapter: world-model (and structure) updates on collected data, seen by the MIST-state transform."""

import pytest
import torch
from test_mist_state import _agent, _short_env
from torchrl.collectors import Collector

from mist_torchrl.policies.adaptation import WorldModelAdapter
from mist_torchrl.policies.mist_state import MIST_OBS, MistStateTransform


def _collect(parts, frames=160, num_envs=4):
    env = _short_env(num_envs, episode_length=20)
    env.append_transform(MistStateTransform(parts, features="mist" if parts.structure is not None else "latent"))
    collector = Collector(env, None, frames_per_batch=frames, total_frames=frames)
    data = next(iter(collector))
    collector.shutdown()
    return env, data


def test_adaptation_lowers_the_world_model_loss_and_the_transform_reads_it():
    parts = _agent()
    env, data = _collect(parts)
    adapter = WorldModelAdapter(parts, batch_size=4, seq_len=8, size=1000, model_lr=1e-3)
    assert not adapter.ready() and adapter.update(3) == {}  # nothing stored yet: no update
    adapter.extend(data)
    assert adapter.ready()
    mask = {id(p) for p in parts.structure.parameters()}  # the actor reads the mask: a registered part of it
    actor_net = [p for p in parts.actor.parameters() if id(p) not in mask]
    actor_before = [p.detach().clone() for p in actor_net]
    structure_before = [p.detach().clone() for p in parts.structure.parameters()]
    observation = data[:, :1].clone()  # the same first steps, filtered before and after adaptation
    before = env.transform[-1]._reset(observation.clone(), observation.clone())[MIST_OBS]

    torch.manual_seed(0)
    first = adapter.update(1)["loss_model_reco"]
    for _ in range(40):
        last = adapter.update(1)
    assert adapter.updates == 41
    assert last["loss_model_reco"] < 0.8 * first, (first, last)
    assert {"loss_mist_sufficiency", "loss_mist_sparsity"} <= set(last)  # the structure trains too
    # The structure moved, Dreamer's actor did not (the downstream policy replaces it).
    assert any(not torch.equal(a, p) for a, p in zip(structure_before, parts.structure.parameters()))
    assert actor_net and all(torch.equal(a, p) for a, p in zip(actor_before, actor_net))
    after = env.transform[-1]._reset(observation.clone(), observation.clone())[MIST_OBS]
    assert not torch.allclose(before, after)  # the transform holds the adapted modules


def test_adapter_refuses_a_flat_batch():
    parts = _agent(structure=False)
    _, data = _collect(parts, frames=80)
    adapter = WorldModelAdapter(parts, batch_size=2, seq_len=4, size=500)
    with pytest.raises(ValueError, match=r"expected a collector batch \[num_envs, time\], got batch size \(80,\)"):
        adapter.extend(data.reshape(-1))
    with pytest.raises(ValueError, match="model_lr must be > 0, got 0"):
        WorldModelAdapter(parts, model_lr=0)
