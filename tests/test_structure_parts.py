import math

import pytest
import torch
from tensordict import TensorDict

from mist_torchrl.evaluation.probes import probe_r2
from mist_torchrl.structure.mask import MASK_GATE, GatedMask
from mist_torchrl.structure.mine import MINE, gaussian_mi
from mist_torchrl.structure.networks import MaskedFeaturesModule, MistStructure


def _gaussians(n, d, rho):
    x = torch.randn(n, d)
    return x, rho * x + math.sqrt(1 - rho**2) * torch.randn(n, d)


def _train_mine(rho, steps=400):
    mine = MINE(1, 1, hidden=64)
    opt = torch.optim.Adam(mine.parameters(), lr=2e-3)
    for _ in range(steps):
        surrogate, _ = mine(*_gaussians(512, 1, rho))
        opt.zero_grad()
        (-surrogate).backward()
        opt.step()
    return mine


def test_mine_estimates_correlated_gaussian_mi():
    """A short run already lands near the truth; the full grid is benchmarks/mine_gaussians.py."""
    truth = gaussian_mi(1, 0.9)
    estimate = _train_mine(0.9).estimate(*_gaussians(20000, 1, 0.9))
    assert abs(estimate - truth) / truth < 0.1, (estimate, truth)
    assert abs(_train_mine(0.0).estimate(*_gaussians(20000, 1, 0.0))) < 0.05


def test_mine_surrogate_gradient_is_the_dv_gradient_when_ema_is_the_batch():
    mine = MINE(2, 2, hidden=8, ema_rate=1.0)
    x, y = _gaussians(64, 2, 0.5)
    params = list(mine.parameters())
    torch.manual_seed(3)
    surrogate, estimate = mine(x, y)
    ours = torch.autograd.grad(surrogate, params)
    torch.manual_seed(3)
    perm = torch.randperm(64)
    marg = mine.statistics(x, y[perm])
    dv = mine.statistics(x, y).mean() - (torch.logsumexp(marg, 0) - math.log(64))
    reference = torch.autograd.grad(dv, params)
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(ours, reference))
    assert torch.allclose(estimate, dv.detach())
    assert not estimate.requires_grad


def test_mine_moving_average_lags_the_batch():
    mine = MINE(1, 1, hidden=8, ema_rate=0.1)
    mine(*_gaussians(64, 1, 0.5))
    first = mine.log_ema.clone()
    with torch.no_grad():
        mine.statistics.net[-1].bias.add_(3.0)  # shifts log E_Q[exp T] by exactly 3
    mine(*_gaussians(64, 1, 0.5))
    # log((1 - r) ema + r ema e^3) - log(ema) = log(0.9 + 0.1 e^3) = 1.07 (up to batch noise), not the full 3
    assert 0.9 < (mine.log_ema - first).item() < 1.25


def test_mine_rejects_bad_arguments():
    with pytest.raises(ValueError, match="ema_rate"):
        MINE(1, 1, ema_rate=0.0)
    with pytest.raises(ValueError, match="num_shuffles"):
        MINE(1, 1, num_shuffles=0)
    with pytest.raises(ValueError, match="same batch size"):
        MINE(1, 1)(torch.zeros(4, 1), torch.zeros(3, 1))


def test_gated_mask_forward_and_straight_through_gradient():
    mask = GatedMask(3, init_open=0.0)
    with torch.no_grad():
        mask.b_gate.copy_(torch.tensor([1.0, -5.0, -0.5]))
        mask.r_mag.copy_(torch.tensor([math.log(2.0), 0.0, 0.0]))
    latent = torch.tensor([[0.2, 0.3, 1.0], [0.2, 0.3, 0.1]])
    masked, gate = mask(latent)
    assert gate.tolist() == [[1.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
    assert torch.allclose(masked, torch.tensor([[0.4, 0.0, 1.0], [0.4, 0.0, 0.0]]))
    masked.sum().backward()
    assert mask.b_gate.grad[2] != 0  # a gate near its threshold gets a gradient through the surrogate
    sparsity = mask.sparsity(latent)
    assert 0 < sparsity.item() < 3


@pytest.mark.parametrize("gate", ["paper", "coordinate", "block"])
def test_frozen_mask_matches_forward_and_follows_weight_updates(gate):
    torch.manual_seed(0)
    groups = torch.arange(6) // 2 if gate == "block" else None
    mask = GatedMask(6, gate=gate, groups=groups, active=torch.tensor([1, 1, 1, 1, 0, 1]).bool())
    latent = torch.randn(32, 6, requires_grad=True)
    for sign in (1.0, -1.0):  # before and after an in-place "optimizer step": the coefficient cache must follow
        with torch.no_grad():
            mask.b_gate.copy_(sign * torch.tensor([1.0, 1.0, -1.0, -1.0, 0.5, -0.5]))
            mask.r_mag.copy_(0.3 * torch.randn(6))
            mask.b_mag.copy_(0.3 * torch.randn(6))
        masked, gate_ = mask(latent)
        frozen, frozen_gate = mask.frozen(latent)
        assert torch.allclose(frozen, masked) and torch.equal(frozen_gate, gate_)
        assert 0 < gate_[:, :4].mean() < 1  # some coordinates open, some closed
    frozen.sum().backward()
    assert all(p.grad is None for p in mask.parameters())
    assert torch.allclose(latent.grad, frozen_gate * torch.where(mask.active, mask.r_mag.exp(), 1.0))


def test_sparsity_alone_closes_gates():
    mask = GatedMask(4)
    opt = torch.optim.Adam(mask.parameters(), lr=0.05)
    latent = torch.randn(64, 4) * 0.1
    for _ in range(200):
        loss = mask.sparsity(latent)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert mask(latent)[1].mean() < 0.05


def _closed_belief_structure():
    structure = MistStructure(state_dim=2, belief_dim=3, action_dim=1, cover="belief")  # z passes, h masked
    with torch.no_grad():
        structure.mask.b_gate.fill_(-10.0)  # every covered gate closed
    return structure


def test_masked_features_module_keys_prefix_and_gate():
    structure = _closed_belief_structure()
    module = MaskedFeaturesModule(structure, state_key=("next", "state"), belief_key=("next", "belief"),
                                  gate_key=MASK_GATE)
    td = TensorDict({"next": {"state": torch.ones(4, 2), "belief": torch.ones(4, 3)}}, [4])
    module(td)
    assert torch.equal(td["next", "mist_state"], torch.ones(4, 2))  # not covered: passes through
    assert torch.equal(td["next", "mist_belief"], torch.zeros(4, 3))  # covered and closed
    assert torch.equal(td["next", MASK_GATE], torch.tensor([[1.0, 1.0, 0.0, 0.0, 0.0]] * 4))
    assert "mist_state" not in td.keys()  # written under the inputs' prefix only


def test_masked_features_module_frozen_or_training_and_the_mask_left_as_it_is():
    """The one module that applies the mask: frozen (actor, value) it agrees with GatedMask.frozen and no gradient
    reaches the mask; frozen=False the mask trains through it; wrapping never rewrites the mask."""
    structure = _closed_belief_structure()
    active_before = structure.mask.active.clone()
    latent = torch.full((3, 5), 0.5)
    td = MaskedFeaturesModule(structure)(TensorDict({"state": latent[:, :2], "belief": latent[:, 2:]}, [3]))
    masked = torch.cat([td["mist_state"], td["mist_belief"]], -1)
    assert torch.equal(masked, structure.mask.frozen(latent)[0])
    assert torch.equal(masked, torch.tensor([[0.5, 0.5, 0.0, 0.0, 0.0]] * 3))
    assert torch.equal(structure.mask.active, active_before)

    with torch.no_grad():
        structure.mask.b_gate.fill_(10.0)  # open: the magnitude weights shape the output
    latent.requires_grad_(True)  # the latent still carries gradient in both cases
    for frozen in (True, False):
        structure.zero_grad(set_to_none=True)
        td = MaskedFeaturesModule(structure, frozen=frozen)(TensorDict({"state": latent[:, :2],
                                                                        "belief": latent[:, 2:]}, [3]))
        (td["mist_state"].sum() + td["mist_belief"].sum()).backward()
        reached = any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in structure.mask.parameters())
        assert reached == (not frozen), frozen


def test_probe_r2_separates_encoded_from_absent_factors():
    factors = torch.rand(3000, 3) * 2 - 1
    latent = torch.cat([torch.tanh(factors[:, :2] @ torch.tensor([[1.0, 0.5], [-0.3, 1.0]])),
                        torch.randn(3000, 2)], -1)
    r2 = probe_r2(latent, factors, names=["a", "b", "c"], steps=600)
    assert r2["a"] > 0.9 and r2["b"] > 0.9 and r2["c"] < 0.1
    assert probe_r2(latent[:, :0], factors, names=["a", "b", "c"]) == {"a": 0.0, "b": 0.0, "c": 0.0}


def test_probe_r2_is_not_blown_up_by_a_rarely_open_gate():
    """A masked coordinate that is zero on the whole fitting split but moves on held-out samples."""
    torch.manual_seed(0)
    factors = torch.rand(3000, 2) * 2 - 1
    rare = torch.zeros(3000)
    held_out = torch.randperm(3000, generator=torch.Generator().manual_seed(0))[1200:]  # probe_r2's split, seed 0
    rare[held_out[:3]] = 5.0  # closed on every fitting sample, open on three held-out ones
    latent = torch.stack([torch.tanh(factors[:, 0]), rare], -1)
    r2 = probe_r2(latent, factors, names=["a", "b"], steps=600)
    assert r2["a"] > 0.9 and -0.1 < r2["b"] < 0.1, r2


def test_probe_r2_of_a_constant_factor_is_undefined_not_a_huge_negative():
    """A factor that never varies (the RoboSuite scene's cube sizes) has no variance to explain: NaN, and the
    other factors keep their scores."""
    factors = torch.rand(2000, 2) * 2 - 1
    factors = torch.cat([factors, torch.full((2000, 1), 0.022)], -1)
    latent = torch.cat([torch.tanh(factors[:, :1]), torch.randn(2000, 2)], -1)
    r2 = probe_r2(latent, factors, names=["a", "b", "size"], steps=400, groups=torch.arange(2000) // 50)
    assert math.isnan(r2["size"]) and r2["a"] > 0.9 and r2["b"] < 0.1, r2
    # no coordinates to fit (closed gates): the varying factors score 0, the constant one stays undefined
    empty = probe_r2(latent[:, :0], factors, names=["a", "b", "size"], groups=torch.arange(2000) // 50)
    assert empty["a"] == 0.0 and empty["b"] == 0.0 and math.isnan(empty["size"]), empty


@pytest.mark.slow
@pytest.mark.parametrize("d, rho", [(1, 0.5), (1, 0.9), (5, 0.5), (5, 0.9), (10, 0.5)])
def test_mine_within_five_percent_on_standard_grid(d, rho):
    """The issue's protocol: 2x256 ELU, Adam 5e-4, batch 4096, 2000 steps, 100k evaluation samples."""
    import sys

    from conftest import ROOT

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from mine_gaussians import run_case

    result = run_case(d, rho, batch=4096, steps=2000, lr=5e-4, shuffles=1, eval_samples=100_000, seed=0)
    assert abs(result["rel_error"]) < 0.05, result


def test_coordinate_gate_ignores_the_input():
    mask = GatedMask(3, gate="coordinate")
    with torch.no_grad():
        mask.b_gate.copy_(torch.tensor([0.5, -0.5, 0.5]))
    _, gate = mask(torch.tensor([[0.0, 5.0, -3.0], [9.0, 0.1, 0.0]]))
    assert gate.tolist() == [[1.0, 0.0, 1.0], [1.0, 0.0, 1.0]]
    with pytest.raises(ValueError, match=r"gate='soft' is out of range: valid choices: paper, coordinate, block"):
        GatedMask(3, gate="soft")
