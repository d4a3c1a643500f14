"""The seven silent traps of putting the structure loss into TorchRL's DreamerV3 script, each made loud.

Wired wrongly, each raises or gives one :class:`DropInWarning` naming the fix; wired rightly, none of them speaks.
"""

import gc
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.objectives import DreamerV3ModelLoss
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3Optimizer

from mist_torchrl.structure import GatedMask, MistStructure, MistStructureLoss, masked_features_module
from mist_torchrl.structure.dropin import DropInWarning

S, H, A = 3, 2, 1


def _structure():
    torch.manual_seed(0)
    structure = MistStructure(state_dim=S, belief_dim=H, action_dim=A, hidden_dim=8, mine_hidden=8)
    with torch.no_grad():  # DreamerV3's reward head starts at zero (the same NLL for every reward): not here
        for p in structure.reward_head.parameters():
            p.normal_()
    return structure


def _model_loss():
    return DreamerV3ModelLoss(TensorDictModule(torch.nn.Linear(2, 2), in_keys=["x"], out_keys=["y"]))


def _batch(reward_key=("next", "true_reward"), **extra):
    td = TensorDict({("next", "state"): torch.randn(4, 5, S), ("next", "belief"): torch.randn(4, 5, H),
                     "action": torch.randn(4, 5, A), reward_key: torch.randn(4, 5, 1)}, [4, 5])
    for key, value in extra.items():
        td["next", key] = value
    return td


def _drop_ins(record):
    return [str(w.message) for w in record if issubclass(w.category, DropInWarning)]


def _update(loss, optimizer, batch):
    out = loss(batch)
    optimizer.zero_grad()
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    optimizer.step()
    return out


def _reader(structure, keys=("mist_state", "mist_belief")):
    """An actor-like sequence: the mask in front of a module reading ``keys``."""
    net = TensorDictModule(lambda s, b: torch.cat([s, b], -1).sum(-1, keepdim=True), in_keys=list(keys),
                           out_keys=["action"])
    return TensorDictSequential(masked_features_module(structure), net)


# (1) the true reward, never the prediction


def test_from_model_loss_follows_the_model_loss_true_reward_key():
    structure, model_loss = _structure(), _model_loss()
    loss = MistStructureLoss.from_model_loss(model_loss, structure)
    loss.set_progress(0.0)
    model_loss.set_keys(true_reward="actual_reward")  # after from_model_loss
    output = _batch(("next", "actual_reward"), reward=torch.full((4, 5, 1), 50.0))  # ("next","reward"): prediction
    reference = MistStructureLoss(structure)
    reference.set_keys(reward=("next", "actual_reward"))
    reference.set_progress(0.0)
    torch.testing.assert_close(loss(output)["mist_sufficiency"], reference(output)["mist_sufficiency"])
    reference.set_keys(reward=("next", "reward"))
    assert not torch.allclose(loss(output)["mist_sufficiency"], reference(output)["mist_sufficiency"])  # it tells
    with pytest.raises(KeyError, match="actual_reward"):  # absent: an error, not the prediction
        loss(output.exclude(("next", "actual_reward")))


def test_the_raw_reward_fallback_refuses_a_model_output():
    structure = _structure()
    loss = MistStructureLoss(structure)
    loss.set_progress(0.0)
    output = _batch(("next", "reward"), reward_logits=torch.randn(4, 5, 255))  # a world model's output
    with pytest.raises(KeyError, match=r"prediction.*from_model_loss"):
        loss(output)
    predicted = _batch(("next", "reward"))
    predicted["next", "reward"] = predicted["next", "reward"].requires_grad_()  # not detached: a prediction too
    with pytest.raises(KeyError, match="prediction"):
        loss(predicted)
    loss(_batch(("next", "reward")))  # a replay sample's reward is read as before


# (2) the schedules never driven


def test_no_total_steps_and_no_set_progress_warns_at_the_first_call():
    structure = _structure()
    _reader(structure)
    with pytest.warns(DropInWarning, match=r"total_steps=.*set_progress"):
        MistStructureLoss(structure)(_batch())
    for driven in (MistStructureLoss(structure, total_steps=10), MistStructureLoss(structure)):
        if driven.total_steps is None:
            driven.set_progress(0.0)  # driven from the start, even at 0
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            driven(_batch())
        assert not _drop_ins(record)


# (3) total_steps counts optimizer updates


def test_total_steps_counts_optimizer_updates_not_calls():
    structure = _structure()
    _reader(structure)
    loss = MistStructureLoss(structure, total_steps=4, schedule_start=0.0)
    batch = _batch()
    for _ in range(3):
        loss(batch)  # calls that no update follows
    assert float(loss.progress) == 0.0
    optimizer = torch.optim.Adam(loss.param_groups(lr=1e-3))
    for _ in range(2):
        _update(loss, optimizer, batch)
    loss(batch)  # a logging call after the updates
    assert float(loss.progress) == 0.5
    for _ in range(3):
        _update(loss, optimizer, batch)
    assert float(loss.progress) == 1.0


def test_a_frame_count_as_total_steps_is_named_when_the_run_ends():
    structure = _structure()
    _reader(structure)
    loss = MistStructureLoss(structure, total_steps=5000)  # TorchRL's total_frames, not its ~200 updates
    optimizer = torch.optim.Adam(loss.param_groups(lr=1e-3))
    for _ in range(3):
        _update(loss, optimizer, _batch())
    with pytest.warns(DropInWarning, match=r"3 updates ran with total_steps=5000.*not environment frames"):
        del loss, optimizer
        gc.collect()


# (4) the structure in no optimizer


def test_structure_parameters_in_no_optimizer_warn_naming_param_groups():
    structure = _structure()
    actor = _reader(structure)
    loss = MistStructureLoss(structure, total_steps=10)
    model = torch.nn.Linear(2, 1)
    # As in TorchRL's script: one optimizer per loss; the actor's holds the mask (registered in the actor).
    opt_model = torch.optim.Adam(model.parameters())
    opt_actor = torch.optim.Adam(actor.parameters())
    assert {id(p) for p in structure.mask.parameters()} <= {id(p) for p in actor.parameters()}
    batch = _batch()
    with pytest.warns(DropInWarning, match=r"mine, reward_head parameters were in no optimizer.*param_groups"):
        for _ in range(2):
            out = loss(batch)
            total = sum(v for k, v in out.items() if k.startswith("loss_")) + model(torch.ones(2)).sum()
            opt_model.zero_grad()
            total.backward()
            opt_model.step()
            opt_actor.zero_grad(set_to_none=True)
            opt_actor.step()
    assert float(loss.progress) == 0.0  # nothing updated the structure: no update counted


# (5) sizes named, not a broadcast error


def test_a_wrong_state_dim_is_named_at_the_actor_dummy_forward():
    structure = _structure()
    actor = _reader(structure)
    dummy = TensorDict({"state": torch.randn(1, 2, 16), "belief": torch.randn(1, 2, H)}, [1, 2])
    with pytest.raises(ValueError, match=r"state_dim=3, belief_dim=2; got state \(1, 2, 16\) and belief \(1, 2, 2\)"):
        actor(dummy)
    with pytest.raises(ValueError, match=r"GatedMask over 5 coordinates got a latent of shape \(2, 7\)"):
        GatedMask(5)(torch.randn(2, 7))
    with pytest.raises(ValueError, match="state_dim"):
        GatedMask(5).frozen(torch.randn(2, 7))


# (6) the structure under the script's warm-up


def test_the_structure_under_dreamer_v3_optimizer_warm_up_warns_at_the_first_step():
    structure = _structure()
    _reader(structure)
    loss = MistStructureLoss(structure, total_steps=200)
    optimizer = DreamerV3Optimizer(loss.param_groups(lr=1e-3))  # default warmup_steps=1000
    with pytest.warns(DropInWarning, match=r"warmup_steps=1000.*param_groups\(lr=\.\.\., warmup_steps=0\)"):
        _update(loss, optimizer, _batch())


def test_the_structure_under_a_linear_lr_warm_up_warns():
    """TorchRL's script: Adam and LinearLR(start_factor=1/1000, total_iters=1000), about 200 updates."""
    structure = _structure()
    _reader(structure)
    loss = MistStructureLoss(structure, total_steps=200)
    model = torch.nn.Linear(2, 1)
    optimizer = torch.optim.Adam([{"params": list(model.parameters())}, *loss.param_groups(lr=1e-3)])
    scheduler = torch.optim.lr_scheduler.LinearLR(optimizer, start_factor=1e-3, total_iters=1000)
    with pytest.warns(DropInWarning, match=r"lr scheduler.*optimizer of their own"):
        for _ in range(2):
            _update(loss, optimizer, _batch())
            scheduler.step()


def test_the_warm_up_against_a_run_driven_by_set_progress():
    """TorchRL's script shape with set_progress(frames / total_frames): 8 updates per 200 frames of 5,000."""
    structure = _structure()
    _reader(structure)
    loss = MistStructureLoss(structure)
    optimizer = DreamerV3Optimizer(loss.param_groups(lr=1e-3))  # warmup_steps=1000 over a ~200-update run
    with pytest.warns(DropInWarning, match=r"warmup_steps=1000.*of the run's 200"):
        for frames in range(400, 1200, 200):
            for _ in range(8):
                loss.set_progress(frames / 5000)
                _update(loss, optimizer, _batch())


def test_a_short_warm_up_or_none_is_not_reported():
    """The recipe's shape: every group under a short warm-up, set_progress moving with the collected frames."""
    structure = _structure()
    _reader(structure)
    for warmup_steps, groups in ((10, {}), (1000, {"warmup_steps": 0})):
        loss = MistStructureLoss(structure)
        optimizer = DreamerV3Optimizer(loss.param_groups(lr=1e-3, **groups), warmup_steps=warmup_steps)
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            for update in range(30):
                loss.set_progress(0.3 + 0.001 * update)
                _update(loss, optimizer, _batch())
        assert not _drop_ins(record)


# (7) an actor that ignores the mask


def test_an_actor_reading_the_unmasked_latent_warns_at_its_first_call():
    structure = _structure()
    latent = TensorDict({"state": torch.randn(1, 2, S), "belief": torch.randn(1, 2, H)}, [1, 2])
    with pytest.warns(DropInWarning, match=r"unmasked latent.*in_keys=\['mist_belief', 'mist_state'\]"):
        _reader(structure, keys=("state", "belief"))(latent)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        _reader(structure)(latent)
    assert not _drop_ins(record)


def test_a_structure_no_masked_module_reads_warns_at_the_first_call():
    structure = _structure()
    loss = MistStructureLoss(structure, total_steps=10)
    with pytest.warns(DropInWarning, match=r"masked_features_module\(structure\).*mist_state"):
        loss(_batch())


def test_right_wiring_is_silent():
    """TorchRL's script wired as the fixes say: not one drop-in warning over a short run."""
    structure = _structure()
    model_loss = _model_loss()
    actor = _reader(structure)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        loss = MistStructureLoss.from_model_loss(model_loss, structure, total_steps=5)
        optimizer = DreamerV3Optimizer(loss.param_groups(lr=1e-3, warmup_steps=0))
        actor(TensorDict({"state": torch.randn(1, 2, S), "belief": torch.randn(1, 2, H)}, [1, 2]))
        for _ in range(5):
            _update(loss, optimizer, _batch(reward=torch.full((4, 5, 1), 50.0), reward_logits=torch.randn(4, 5, 9)))
        assert float(loss.progress) == 1.0
        del loss, optimizer
        gc.collect()
    assert not _drop_ins(record)
