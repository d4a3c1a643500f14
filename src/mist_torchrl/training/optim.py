"""DreamerV3's optimizer over flat per-group buffers: TorchRL's update, fewer kernel launches."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import torch

__all__ = ["ForeachDreamerV3Optimizer", "dreamer_param_groups", "make_dreamer_optimizer"]


@dataclass
class _Bucket:
    """The parameters of one group that share a device and dtype and had a gradient when it was built.

    ``rms``, ``momentum``, ``grad`` and ``scratch`` are flat float32 buffers of all their elements; the
    ``*_views`` are their slices, shaped like the parameters (``rms_views``/``momentum_views`` are the
    tensors ``optimizer.state[p]`` holds)."""

    index: list[int]  # positions in the group's ``params``
    params: list[torch.Tensor]
    counts: torch.Tensor  # elements per parameter, on the device (AGC scales -> per element)
    total: int
    rms: torch.Tensor
    momentum: torch.Tensor
    grad: torch.Tensor
    scratch: torch.Tensor
    rms_views: list[torch.Tensor]
    momentum_views: list[torch.Tensor]
    grad_views: list[torch.Tensor]
    scratch_views: list[torch.Tensor]
    low: torch.Tensor | None  # the update in the parameters' dtype when it is not float32
    low_views: list[torch.Tensor] | None


@dataclass
class _Plan:
    group: dict  # the param group it was built for (load_state_dict replaces the groups)
    has_grad: tuple[bool, ...]
    buckets: list[_Bucket]


def _views(flat: torch.Tensor, shapes: list[torch.Size]) -> list[torch.Tensor]:
    out, offset = [], 0
    for shape in shapes:
        n = shape.numel()
        out.append(flat[offset:offset + n].view(shape))
        offset += n
    return out


class ForeachDreamerV3Optimizer(torch.optim.Optimizer):
    """TorchRL's :class:`~torchrl.trainers.algorithms.dreamer_v3.DreamerV3Optimizer` (adaptive gradient
    clipping by the parameter norm, bias-corrected RMS normalisation, bias-corrected momentum of the
    normalised gradient, linear learning-rate warm-up, one step counter per param group) computed over
    flat buffers.

    Per param group and (device, dtype), the moment estimates live in one flat float32 buffer each, and
    the gradients are gathered into another, so every elementwise stage of the update is one kernel over
    all the group's elements instead of one multi-tensor op over a list of tensors (which on CPU is one
    op per tensor). The per-parameter norms of AGC come from ``torch._foreach_norm``; the per-parameter
    clip scales are spread over the elements with ``repeat_interleave`` (``output_size`` given: no host
    sync). The arithmetic is TorchRL's, op for op and in the same order, so the two agree to float
    rounding (``tests/test_optim.py`` steps both side by side; on CPU they came out bit for bit equal).
    Per step the only Python loops over parameters build the lists of their gradients; there is no
    host sync. Memory: four float32 buffers the size of the parameters (moments, gradient copy,
    scratch) against TorchRL's two plus its per-step temporaries.

    Same keyword arguments and defaults as TorchRL's class, same behaviour at the edges: parameters without
    a gradient are skipped (their state is neither created nor decayed), a step with no gradient at all
    raises ``RuntimeError``, moments are float32 whatever the parameter dtype.

    **State dicts are interchangeable with TorchRL's class**, both ways: the param groups hold the same
    keys (``lr``, ``agc``, ``parameter_norm_min``, ``beta1``, ``beta2``, ``eps``, ``warmup_steps``,
    ``step``) and ``state[p]`` is ``{"rms", "momentum"}``, float32 tensors shaped like ``p`` (here views
    of the flat buffers). After :meth:`load_state_dict` (or when the set of parameters with a gradient
    changes) the next step copies the state into fresh flat buffers. Replacing a state tensor in
    ``optimizer.state`` by hand (rather than writing into it) is not seen until then.

    Keyword Args:
        lr (float): learning rate after warm-up. Default: ``4e-5``.
        agc (float): maximum gradient norm as a fraction of the clamped parameter norm; 0 disables
            clipping. Default: ``0.3``.
        parameter_norm_min (float): lower bound of the parameter norms used for clipping. Default: ``1e-3``.
        beta1 (float): decay of the normalised-gradient momentum. Default: ``0.9``.
        beta2 (float): decay of the squared-gradient average. Default: ``0.999``.
        eps (float): added to the RMS denominator. Default: ``1e-20``.
        warmup_steps (int): updates until the full learning rate (from 0 at the first); 0: none.
            Default: ``1000``.
    """

    def __init__(
        self,
        parameters: Iterable[torch.Tensor] | Iterable[dict[str, Any]],
        *,
        lr: float = 4e-5,
        agc: float = 0.3,
        parameter_norm_min: float = 1e-3,
        beta1: float = 0.9,
        beta2: float = 0.999,
        eps: float = 1e-20,
        warmup_steps: int = 1000,
    ):
        defaults = {"lr": lr, "agc": agc, "parameter_norm_min": parameter_norm_min, "beta1": beta1,
                    "beta2": beta2, "eps": eps, "warmup_steps": warmup_steps, "step": 0}
        super().__init__(parameters, defaults)
        self._plans: list[_Plan | None] = []

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self._plans = []

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._plans = []  # the next step moves the loaded state into fresh flat buffers

    def _plan(self, index: int, group: dict, grads: list[torch.Tensor | None]) -> _Plan:
        has_grad = tuple(g is not None for g in grads)
        while len(self._plans) <= index:
            self._plans.append(None)
        plan = self._plans[index]
        if plan is not None and plan.group is group and plan.has_grad == has_grad:
            return plan
        params = group["params"]
        if plan is not None:  # the parameters that leave the flat buffers keep a copy of their state
            for i, p in enumerate(params):
                if not has_grad[i] and self.state.get(p):
                    self.state[p] = {k: v.clone() for k, v in self.state[p].items()}
        keyed: dict[tuple[torch.device, torch.dtype], list[int]] = {}
        for i, p in enumerate(params):
            if has_grad[i]:
                keyed.setdefault((p.device, p.dtype), []).append(i)
        buckets = [self._bucket(params, index_, device, dtype) for (device, dtype), index_ in keyed.items()]
        plan = _Plan(group, has_grad, buckets)
        self._plans[index] = plan
        return plan

    @torch.no_grad()
    def _bucket(self, params: list[torch.Tensor], index: list[int], device, dtype) -> _Bucket:
        members = [params[i] for i in index]
        shapes = [p.shape for p in members]
        numels = [p.numel() for p in members]
        total = sum(numels)

        def flat():
            return torch.zeros(total, dtype=torch.float32, device=device)

        rms, momentum, grad, scratch = flat(), flat(), flat(), flat()
        rms_views, momentum_views = _views(rms, shapes), _views(momentum, shapes)
        for p, r, m in zip(members, rms_views, momentum_views):
            state = self.state[p]
            if state:  # carried over from earlier buffers or a loaded state dict
                r.copy_(state["rms"])
                m.copy_(state["momentum"])
            state["rms"], state["momentum"] = r, m
        low = None if dtype == torch.float32 else torch.zeros(total, dtype=dtype, device=device)
        return _Bucket(
            index=index, params=members, counts=torch.tensor(numels, dtype=torch.long, device=device),
            total=total, rms=rms, momentum=momentum, grad=grad, scratch=scratch, rms_views=rms_views,
            momentum_views=momentum_views, grad_views=_views(grad, shapes), scratch_views=_views(scratch, shapes),
            low=low, low_views=None if low is None else _views(low, shapes),
        )

    @torch.no_grad()
    def step(self, closure: Callable[[], torch.Tensor] | None = None) -> torch.Tensor | None:
        """One update of every parameter with a gradient; returns the closure's loss (or ``None``)."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        all_grads = [[p.grad for p in group["params"]] for group in self.param_groups]
        if all(g is None for grads in all_grads for g in grads):
            raise RuntimeError("DreamerV3 optimizer received no parameter gradients.")
        for index, (group, grads) in enumerate(zip(self.param_groups, all_grads)):
            group["step"] += 1
            plan = self._plan(index, group, grads)
            for bucket in plan.buckets:
                bucket_grads = grads if len(bucket.index) == len(grads) else [grads[i] for i in bucket.index]
                self._update(group, bucket, bucket_grads)
        return loss

    @staticmethod
    def _update(group: dict, b: _Bucket, grads: list[torch.Tensor]) -> None:
        step = group["step"]
        warmup_steps = group["warmup_steps"]
        lr = group["lr"] * (min(1.0, (step - 1) / warmup_steps) if warmup_steps else 1.0)
        beta1, beta2 = group["beta1"], group["beta2"]
        g = b.grad
        torch._foreach_copy_(b.grad_views, grads)  # float32, whatever the gradients' dtype
        if group["agc"]:
            n = len(b.params)
            if b.low is None:
                weights = b.params
            else:  # the norm of the float32 parameter, as TorchRL takes it
                torch._foreach_copy_(b.scratch_views, b.params)
                weights = b.scratch_views
            norms = torch.stack(torch._foreach_norm(b.grad_views + weights))
            grad_norm, weight_norm = norms[:n], norms[n:]
            limit = weight_norm.clamp_min_(group["parameter_norm_min"]).mul_(group["agc"])
            scale = limit / torch.maximum(grad_norm, limit)
            g.mul_(torch.repeat_interleave(scale, b.counts, output_size=b.total))
        b.rms.mul_(beta2).addcmul_(g, g, value=1 - beta2)
        denominator = torch.div(b.rms, 1 - beta2**step, out=b.scratch).sqrt_().add_(group["eps"])
        g.div_(denominator)  # the normalised gradient
        b.momentum.mul_(beta1).add_(g, alpha=1 - beta1)
        torch.div(b.momentum, 1 - beta1**step, out=b.scratch)  # bias-corrected momentum
        if b.low is None:
            torch._foreach_add_(b.params, b.scratch_views, alpha=-lr)
        else:
            b.low.copy_(b.scratch)
            torch._foreach_add_(b.params, b.low_views, alpha=-lr)


def dreamer_param_groups(loss: torch.nn.Module, *, model_lr: float, lr: float, structure: torch.nn.Module | None = None,
                         structure_lr: float | None = None) -> list[dict]:
    """The learner's parameter groups over a (MIST-)DreamerV3 ``loss``: the world model (``loss.model_loss``) at
    ``model_lr``, everything else the loss holds (actor, value) at ``lr``, and, when given, the ``structure``
    (:class:`~mist_torchrl.structure.MistStructure`: mask, masked reward head, MINE) at ``structure_lr``.
    Each parameter is in exactly one group."""
    for name, value in (("model_lr", model_lr), ("lr", lr)) + ((("structure_lr", structure_lr),) if structure else ()):
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
            raise ValueError(f"{name}={value!r}: a learning rate must be a number > 0")
    model_params = list(loss.model_loss.parameters())
    structure_params = list(structure.parameters()) if structure is not None else []
    taken = {id(p) for p in model_params + structure_params}
    groups = [
        {"params": model_params, "lr": model_lr},
        {"params": [p for p in loss.parameters() if id(p) not in taken], "lr": lr},
    ]
    if structure_params:
        groups.append({"params": structure_params, "lr": structure_lr})
    return groups


def make_dreamer_optimizer(loss: torch.nn.Module, *, model_lr: float, lr: float, agc: float, warmup_steps: int,
                           structure: torch.nn.Module | None = None, structure_lr: float | None = None,
                           foreach: bool = True, optimizer_class: type | None = None) -> torch.optim.Optimizer:
    """DreamerV3's optimizer over :func:`dreamer_param_groups`: :class:`ForeachDreamerV3Optimizer` when
    ``foreach`` (default), else TorchRL's ``DreamerV3Optimizer`` (same update, same state dict), or
    ``optimizer_class`` when given (same constructor)."""
    if optimizer_class is None:
        from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3Optimizer

        optimizer_class = ForeachDreamerV3Optimizer if foreach else DreamerV3Optimizer
    groups = dreamer_param_groups(loss, model_lr=model_lr, lr=lr, structure=structure, structure_lr=structure_lr)
    return optimizer_class(groups, lr=lr, agc=agc, warmup_steps=warmup_steps)

