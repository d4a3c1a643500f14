"""ForeachDreamerV3Optimizer takes TorchRL's DreamerV3Optimizer steps (side by side, same gradients)."""

import copy
import io

import pytest
import torch
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3Optimizer

from mist_torchrl.training.optim import ForeachDreamerV3Optimizer

STEPS = 20
TOL = {"rtol": 1e-5, "atol": 1e-6}


class Net(torch.nn.Module):
    """Several shapes: 2-D weights, biases, a 3-D tensor, a parameter of norm 0 (clamped by AGC), one whose
    gradient is always 0 and one that has no gradient on every third step."""

    def __init__(self):
        super().__init__()
        self.a = torch.nn.Linear(5, 8)
        self.b = torch.nn.Linear(8, 3)
        self.kernel = torch.nn.Parameter(torch.randn(2, 3, 4) * 0.5)
        self.zero_norm = torch.nn.Parameter(torch.zeros(6))
        self.zero_grad_param = torch.nn.Parameter(torch.randn(4) * 0.2)
        self.sometimes = torch.nn.Parameter(torch.randn(3, 2))


def groups(net):
    return [
        {"params": [net.a.weight, net.a.bias, net.kernel, net.zero_norm], "lr": 1e-2},
        {"params": [net.b.weight, net.b.bias, net.zero_grad_param, net.sometimes], "lr": 3e-3},
    ]


def gradients(net, step: int, generator: torch.Generator) -> list:
    """Random gradients whose size changes per parameter and per step (AGC clips some, not others)."""
    grads = []
    for name, p in net.named_parameters():
        scale = torch.exp(2.0 * torch.randn((), generator=generator))
        g = torch.randn(p.shape, generator=generator) * scale
        if name == "zero_grad_param":
            g = torch.zeros_like(p)
        if name == "sometimes" and step % 3 == 2:
            g = None
        grads.append(g)
    return grads


def set_grads(net, grads):
    for p, g in zip(net.parameters(), grads):
        p.grad = None if g is None else g.clone().to(p.dtype)


def pair(warmup_steps, agc=0.3, dtype=torch.float32):
    torch.manual_seed(0)
    net = Net().to(dtype)
    other = copy.deepcopy(net)
    kw = {"lr": 1e-3, "agc": agc, "warmup_steps": warmup_steps}
    return net, DreamerV3Optimizer(groups(net), **kw), other, ForeachDreamerV3Optimizer(groups(other), **kw)


def run(nets_and_opts, steps, generator, check=None):
    for step in range(steps):
        grads = gradients(nets_and_opts[0][0], step, generator)
        for net, opt in nets_and_opts:
            set_grads(net, grads)
            opt.step()
        if check is not None:
            check(step)


def assert_same(net, other, **tol):
    for (name, p), q in zip(net.named_parameters(), other.parameters()):
        torch.testing.assert_close(q, p, **(tol or TOL), msg=lambda m, name=name: f"{name}: {m}")


@pytest.mark.parametrize("warmup_steps", [0, 5])
@pytest.mark.parametrize("agc", [0.3, 0.0])
def test_same_steps_as_torchrl(warmup_steps, agc):
    net, opt, other, foreach = pair(warmup_steps, agc)
    before = [p.detach().clone() for p in net.parameters()]
    run([(net, opt), (other, foreach)], STEPS, torch.Generator().manual_seed(1),
        check=lambda step: assert_same(net, other))
    still = [name for (name, p), b in zip(net.named_parameters(), before) if torch.equal(p, b)]
    assert still == ["zero_grad_param"]  # its normalised gradient is 0 / (0 + eps)
    for group, fgroup in zip(opt.param_groups, foreach.param_groups):
        assert fgroup["step"] == group["step"] == STEPS
    for p, q in zip(net.parameters(), other.parameters()):
        for key in ("rms", "momentum"):
            torch.testing.assert_close(foreach.state[q][key], opt.state[p][key], rtol=1e-5, atol=1e-9)


def test_low_precision_parameters():
    """bfloat16 parameters: float32 moments, the update cast to bfloat16 before it is added (as TorchRL).
    Within one bfloat16 rounding step (they were bit for bit equal where this was written)."""
    net, opt, other, foreach = pair(0, dtype=torch.bfloat16)
    run([(net, opt), (other, foreach)], STEPS, torch.Generator().manual_seed(2),
        check=lambda step: assert_same(net, other, rtol=2**-7, atol=1e-5))
    assert next(iter(foreach.state.values()))["rms"].dtype == torch.float32


def _reload(state_dict, cls, net):
    buffer = io.BytesIO()
    torch.save(state_dict, buffer)
    buffer.seek(0)
    opt = cls(groups(net), lr=1e-3, warmup_steps=5)
    opt.load_state_dict(torch.load(buffer))
    return opt


@pytest.mark.parametrize("source,target", [
    (ForeachDreamerV3Optimizer, ForeachDreamerV3Optimizer),
    (ForeachDreamerV3Optimizer, DreamerV3Optimizer),
    (DreamerV3Optimizer, ForeachDreamerV3Optimizer),
])
def test_state_dict_round_trip(source, target):
    """Saved mid-way (through torch.save) and loaded into a fresh optimizer, on a copy of the weights: the
    two continue as the reference (TorchRL's optimizer, never reloaded) does."""
    net, opt, other, foreach = pair(5)
    generator = torch.Generator().manual_seed(3)
    run([(net, opt), (other, foreach)], STEPS // 2, generator)
    saved_by = foreach if source is ForeachDreamerV3Optimizer else opt
    state_dict = saved_by.state_dict()
    assert set(state_dict["param_groups"][0]) == set(opt.state_dict()["param_groups"][0])
    for key, value in opt.state_dict()["state"].items():
        assert {k: v.shape for k, v in state_dict["state"][key].items()} == {k: v.shape for k, v in value.items()}
    resumed = copy.deepcopy(other if source is ForeachDreamerV3Optimizer else net)
    reloaded = _reload(state_dict, target, resumed)
    run([(net, opt), (other, foreach), (resumed, reloaded)], STEPS // 2, generator,
        check=lambda step: (assert_same(net, other), assert_same(net, resumed)))
    assert [g["step"] for g in reloaded.param_groups] == [STEPS, STEPS]
    if source is target:  # the same class on the same weights: the same steps, exactly
        assert_same(other, resumed, rtol=0.0, atol=0.0)


def test_no_gradient_raises():
    foreach = pair(0)[3]
    with pytest.raises(RuntimeError, match="no parameter gradients"):
        foreach.step()


def test_closure_loss_is_returned():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 1)
    opt = ForeachDreamerV3Optimizer(net.parameters(), lr=1e-2, warmup_steps=0)

    def closure():
        opt.zero_grad()
        loss = net(torch.ones(2, 3)).square().mean()
        loss.backward()
        return loss

    first = opt.step(closure)
    assert first.ndim == 0 and opt.step(closure) < first
