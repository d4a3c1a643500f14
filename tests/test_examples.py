"""The examples under ``examples/`` run, and what they show holds."""

import gc
import sys
import warnings

import pytest
import torch
from conftest import ROOT
from tensordict import TensorDict

sys.path.insert(0, str(ROOT / "examples"))


def test_torchrl_dreamer_v3_drop_in_trains_the_structure():
    """TorchRL's DreamerV3 update loop (model, actor, value; Adam under LinearLR) with the structure wired in as
    the drop-in checks ask: it trains, and not one of them speaks."""
    from torchrl_dreamer_v3_with_mist import main

    from mist_torchrl.structure.dropin import DropInWarning

    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        result = main(updates=40, batch=4, seq_len=12)
        gc.collect()  # the loss's end-of-run check runs when it is collected
    assert not [str(w.message) for w in record if issubclass(w.category, DropInWarning)]
    assert result["sufficiency_last"] < 0.5 * result["sufficiency_first"]  # the masked reward head learns
    assert result["model_last"] < result["model_first"]
    assert result["progress"] == 1.0  # total_steps advanced the schedules without set_progress
    assert result["mist_state_shape"] == (4, 12, 16) and result["mist_belief_shape"] == (4, 12, 32)


def _structure_and_batch():
    from mist_torchrl.structure import MistStructure

    torch.manual_seed(0)
    structure = MistStructure(state_dim=3, belief_dim=2, action_dim=1, hidden_dim=8, mine_hidden=8)
    with torch.no_grad():  # DreamerV3's reward head starts at zero, the same NLL for every reward: not here
        for p in structure.reward_head.parameters():
            p.normal_()
    batch = TensorDict({("next", "state"): torch.randn(4, 5, 3), ("next", "belief"): torch.randn(4, 5, 2),
                        "action": torch.randn(4, 5, 1), ("next", "reward"): torch.randn(4, 5, 1)}, [4, 5])
    return structure, batch


def test_structure_loss_reads_the_true_reward_of_a_model_loss_output():
    """On DreamerV3ModelLoss's output ("next", "reward") is the prediction: the true reward is read instead."""
    from mist_torchrl.structure import MistStructureLoss

    structure, batch = _structure_and_batch()
    loss = MistStructureLoss(structure)
    raw = loss(batch)["mist_sufficiency"]
    predicted = batch.clone()
    predicted["next", "true_reward"] = batch["next", "reward"]
    predicted["next", "reward"] = torch.full_like(batch["next", "reward"], 50.0)  # a model's wrong prediction
    assert torch.allclose(loss(predicted)["mist_sufficiency"], raw)
    predicted["next", "true_reward"] = predicted["next", "reward"]
    assert not torch.allclose(loss(predicted)["mist_sufficiency"], raw)  # the reward read makes a difference


def test_structure_loss_names_missing_keys_and_wrong_sizes():
    from mist_torchrl.structure import MistStructureLoss

    structure, batch = _structure_and_batch()
    loss = MistStructureLoss(structure)
    with pytest.raises(KeyError, match=r"reads .*belief.*, which the input does not have"):
        loss(batch.exclude(("next", "belief")))
    with pytest.raises(KeyError, match=r"true_reward.* or .*reward.*which the input does not have"):
        loss(batch.exclude(("next", "reward")))
    wide = batch.clone()
    wide["next", "state"] = torch.randn(4, 5, 16)
    with pytest.raises(ValueError, match=r"state has 16 \(built for state_dim=3\).*num_categoricals \* num_classes"):
        loss(wide)


def test_structure_loss_warns_when_progress_never_moves():
    from mist_torchrl.structure import MistStructureLoss
    from mist_torchrl.structure.dropin import DropInWarning

    structure, batch = _structure_and_batch()
    loss = MistStructureLoss(structure)
    small = batch[:1, :2]
    with pytest.warns(DropInWarning, match="stay at their start values"):
        loss(small)  # at the first training-mode call, not after 1,000
    stepped = MistStructureLoss(structure, total_steps=4, schedule_start=0.0)
    groups = stepped.param_groups(lr=5e-4)
    assert groups[0]["lr"] == 5e-4 and {id(p) for p in groups[0]["params"]} == {id(p) for p in structure.parameters()}
    optimizer = torch.optim.SGD(groups)
    for _ in range(2):  # updates: a call, then an optimizer step over the structure
        out = stepped(small)
        optimizer.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        optimizer.step()
    stepped(small)  # a call no step follows moves nothing
    assert float(stepped.progress) == 0.5 and stepped.weights()[1] > 0
