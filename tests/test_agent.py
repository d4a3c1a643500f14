"""Agents rebuilt from their spec and from checkpoints (``mist_torchrl.agent``, ``mist_torchrl.checkpoint``)."""

import pytest
import torch

from mist_torchrl.agent import load_agent, make_agent
from mist_torchrl.checkpoint import save_checkpoint
from mist_torchrl.envs import add_recurrent_primer, make_env


def _spec(structure: bool) -> dict:
    dreamer = {"obs_key": "observation", "obs_shape": [32], "hidden_dim": 16, "rnn_hidden_dim": 16,
               "num_categoricals": 4, "num_classes": 4, "obs_embed_dim": 16, "num_blocks": 4, "mlp_layers": 1,
               "imagination_horizon": 3}
    return {"dreamer": dreamer, "action_low": -torch.ones(2), "action_high": torch.ones(2),
            "structure": {"state_dim": 16, "belief_dim": 16, "action_dim": 2, "hidden_dim": 16} if structure else None,
            "structure_loss": {"sufficiency_horizon": 1} if structure else None}


@pytest.mark.parametrize("structure", [True, False])
def test_a_checkpointed_agent_comes_back_with_its_weights(tmp_path, structure):
    torch.manual_seed(0)
    parts = make_agent(_spec(structure))
    with torch.no_grad():  # weights that differ from a fresh build
        for p in parts.loss.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    save_checkpoint(tmp_path, state={"agent": parts.spec, "loss": parts.loss.state_dict(), "counters": {"frames": 7}})
    torch.manual_seed(1)
    again, state = load_agent(tmp_path)
    assert state["counters"]["frames"] == 7
    assert (again.structure is None) == (not structure)
    mine, theirs = parts.loss.state_dict(), again.loss.state_dict()
    assert mine.keys() == theirs.keys()
    assert all(torch.equal(mine[k], theirs[k]) or (mine[k].isnan().all() and theirs[k].isnan().all()) for k in mine)
    env = add_recurrent_primer(make_env("factored", task="default", num_envs=2, seed=3), state_dim=16, belief_dim=16)
    td = env.reset()
    with torch.no_grad():
        out = []
        for agent in (parts, again):  # the same random stream: the same sampled z and action
            torch.manual_seed(5)
            out.append(agent.policy(td.clone()))
    for key in ("state", "action", ("next", "belief")):
        assert torch.equal(out[0][key], out[1][key]), key


def test_checkpoint_without_an_agent_spec_is_refused_by_name(tmp_path):
    save_checkpoint(tmp_path, state={"loss": {}, "counters": {"frames": 0}})
    with pytest.raises(ValueError, match="has no agent spec"):
        load_agent(tmp_path)
    with pytest.raises(FileNotFoundError, match="neither a checkpoint"):
        load_agent(tmp_path / "nothing")
