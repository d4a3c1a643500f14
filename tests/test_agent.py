"""Agents rebuilt from their spec and from checkpoints (``mist_torchrl.agent``, ``mist_torchrl.training.checkpoint``)."""

import pytest
import torch

from mist_torchrl.agent import load_agent, make_agent
from mist_torchrl.envs import add_recurrent_primer, make_env
from mist_torchrl.training.checkpoint import save_checkpoint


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


def test_a_checkpoint_from_before_the_research_switches_went_loads_on_the_paper_path(tmp_path):
    """A spec written at 8ceaf9d holds the removed switches' arguments (and its mask an all-open ``closed``
    buffer); on the paper's path it loads with its weights, and a run that used a removed switch is refused by name."""
    torch.manual_seed(0)
    parts = make_agent(_spec(True))
    old = _spec(True)
    old["dreamer"].update(imagination_reward="world_model", task_blocks=0, decoder_task_grad=True, task_kl_weight=0.5,
                          world_model_heads="task")
    old["structure"].update(projected=False, projection_init="identity", units=False, units_horizon=8, closed=None)
    old["structure_loss"].update(projection_decay=0.0, rate_weight=0.0, units_weight=1.0)
    loss_state = dict(parts.loss.state_dict())
    loss_state["structure_loss.structure.mask.closed"] = torch.zeros(32, dtype=torch.bool)
    save_checkpoint(tmp_path / "old", state={"agent": old, "loss": loss_state, "counters": {"frames": 3}})
    again, _ = load_agent(tmp_path / "old")
    assert all(torch.equal(a, b) or (a.isnan().all() and b.isnan().all())
               for a, b in zip(parts.loss.state_dict().values(), again.loss.state_dict().values()))
    for part, name, value in (("structure", "projected", True), ("structure_loss", "rate_weight", 0.1),
                              ("dreamer", "imagination_reward", "masked"), ("dreamer", "task_blocks", 2)):
        bad = {k: (dict(v) if isinstance(v, dict) else v) for k, v in old.items()}
        bad[part][name] = value
        with pytest.raises(ValueError, match=f"research switch {name}={value!r}, removed after commit 8ceaf9d"):
            make_agent(bad)
