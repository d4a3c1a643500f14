"""Factor units (``mist.units``): their own objective, the mask over them, and what may train them."""

import pytest
import torch
from tensordict import TensorDict

from mist_torchrl.structure import MistStructure, MistStructureLoss
from mist_torchrl.structure.mask import GatedMask
from mist_torchrl.structure.units import FactorUnits


def _sequences(batch=32, time=24, seed=0):
    """A predictable factor (integrates the action, clipped) and an unpredictable one (a random walk)."""
    g = torch.Generator().manual_seed(seed)
    action = torch.rand(batch, time, 1, generator=g) * 2 - 1
    steer = torch.zeros(batch, time)
    walk = torch.zeros(batch, time)
    steer[:, 0] = torch.rand(batch, generator=g) * 2 - 1
    walk[:, 0] = torch.rand(batch, generator=g) * 2 - 1
    for t in range(1, time):
        steer[:, t] = (steer[:, t - 1] + 0.3 * action[:, t, 0]).clamp(-1, 1)
        walk[:, t] = walk[:, t - 1] + 0.3 * torch.randn(batch, generator=g)
    return steer, walk, action


def _fit_dynamics(units: FactorUnits, values: torch.Tensor, action: torch.Tensor, steps: int = 300) -> float:
    """Fit only the per-unit one-step models to fixed unit sequences; return the final mechanisms loss."""
    params = [units.dyn_w1, units.dyn_b1, units.dyn_w2, units.dyn_b2, units.dyn_w3, units.dyn_b3]
    opt = torch.optim.Adam(params, lr=1e-2)
    scale = values.reshape(-1, values.shape[-1]).var(0)
    for _ in range(steps):
        x = units.step(values[:, :-1], action[:, 1:])
        loss = ((x - values[:, 1:]).pow(2) / scale).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach())


def test_mechanisms_term_prefers_units_that_keep_the_noise_apart():
    # Per-unit dynamics read one unit and the action. Units that hold the steered factor and the random walk
    # apart are predicted better than units that mix them: the term the units train on tells the two apart.
    torch.manual_seed(0)
    steer, walk, action = _sequences()
    apart = torch.stack([steer, walk], -1)
    mixed = torch.stack([steer + walk, steer - walk], -1) / 2 ** 0.5
    errors = {}
    for name, values in (("apart", apart), ("mixed", mixed)):
        units = FactorUnits(latent_dim=2, units=2, action_dim=1, dynamics_hidden=16)
        errors[name] = _fit_dynamics(units, values, action)
    assert errors["apart"] < 0.8 * errors["mixed"], errors


def test_units_loss_decreases_and_running_statistics_standardise_the_units():
    torch.manual_seed(0)
    steer, walk, action = _sequences()
    latent = torch.tanh(torch.stack([steer, walk], -1) @ torch.randn(2, 12))
    units = FactorUnits(latent_dim=12, units=4, action_dim=1, hidden=64, momentum=0.1)
    opt = torch.optim.Adam(units.parameters(), lr=3e-3)
    first = None
    for _ in range(200):
        terms = units.loss(latent, action)
        loss = sum(terms.values())
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.6 * first
    assert float(terms["loss_units_reconstruction"]) < 0.3
    with torch.no_grad():
        read = units(latent).reshape(-1, 4)  # what the actor reads: running statistics
    torch.testing.assert_close(read.mean(0), torch.zeros(4), atol=0.15, rtol=0)
    torch.testing.assert_close(read.std(0), torch.ones(4), atol=0.15, rtol=0)


def test_structure_terms_never_train_the_units_and_the_frozen_path_matches():
    torch.manual_seed(0)
    structure = MistStructure(state_dim=6, belief_dim=6, action_dim=2, units=True, gate="coordinate")
    loss = MistStructureLoss(structure, total_steps=10)
    loss.set_progress(0.5)
    td = TensorDict({("next", "state"): torch.randn(4, 10, 6), ("next", "belief"): torch.randn(4, 10, 6),
                     "action": torch.randn(4, 10, 2), ("next", "true_reward"): torch.randn(4, 10, 1)}, [4, 10])
    out = loss(td)
    assert {"loss_units_reconstruction", "loss_units_dynamics"} <= set(out.keys())
    sum(v for k, v in out.items() if k.startswith("loss_mist")).backward()
    for p in structure.mask.units.parameters():
        assert p.grad is None or not p.grad.abs().any()
    assert structure.mask.b_gate.grad is not None  # the mask itself is trained by them
    structure.zero_grad()
    sum(v for k, v in out.items() if k.startswith("loss_units")).backward()
    assert structure.mask.units.enc_w[0].grad.abs().sum() > 0
    # The actor's path: same values as forward, gradient to the latent, none to the units.
    latent = torch.randn(5, 12, requires_grad=True)
    frozen, _ = structure.mask.frozen(latent)
    forward, _ = structure.mask(latent)
    torch.testing.assert_close(frozen, forward)
    structure.zero_grad()
    frozen.sum().backward()
    assert latent.grad.abs().sum() > 0
    assert structure.mask.units.enc_w[0].grad is None


def test_units_validation():
    units = FactorUnits(latent_dim=8, units=8, action_dim=2)
    with pytest.raises(ValueError, match="choose one"):
        GatedMask(8, units=units, projected=True)
    with pytest.raises(ValueError, match="8-dim latent to 8 units"):
        GatedMask(8, units=FactorUnits(latent_dim=8, units=4, action_dim=2))
    with pytest.raises(ValueError, match="need all of them active"):
        GatedMask(8, units=units, active=torch.arange(8) < 4)
    with pytest.raises(ValueError, match="horizon must be a positive integer, got 0"):
        FactorUnits(latent_dim=8, units=8, action_dim=2, horizon=0)
    with pytest.raises(ValueError, match=r"\[batch, time, latent_dim\]"):
        units.loss(torch.randn(4, 8), torch.randn(4, 2))
