"""Gated mask over the world-model latent (paper Appendix D.1).

    gate(s)      = 1(|s| + b_gate > 0)
    magnitude(s) = exp(r_mag) * s + b_mag
    m (.) s      = gate(s) * magnitude(s)

The step gate has no gradient. This module trains it with a straight-through
estimator: the forward pass uses the exact step, the backward pass the
derivative of ``sigmoid(pi / temperature)`` with ``pi = |s| + b_gate``, so
``b_gate`` learns from whatever loss reads the masked latent (sufficiency,
minimality). The gated-SAE alternative (an auxiliary reconstruction through
``ReLU(pi)``, Rajamanoharan et al. 2024) needs a decoder of its own; the
straight-through path needs nothing beyond the mask and lets the sufficiency
loss open exactly the coordinates it uses. The sparsity term of Eq. (l1mask),
``||ReLU(Gate)||_1``, is taken on the relaxed gate ``sigmoid(pi / temperature)``
(see :meth:`GatedMask.sparsity`), whose gradient pushes ``b_gate`` down.
Readers that must not train the mask (actor, value) call
:meth:`GatedMask.frozen`: same values, no straight-through term, and the exact
derivative ``gate * exp(r_mag)`` to the latent. In a TensorDict pipeline the mask is applied by
:class:`~mist_torchrl.structure.networks.MaskedFeaturesModule` (frozen or not), the one module that does.

Which part of the latent: the paper masks "the latent state s" and leaves "the
stochastic component unchanged"; in DreamerV3 terms we read that as the mask
acting on the features the heads read, and expose the choice as ``cover``:
``"both"`` (default: ``state`` and ``belief``), ``"belief"`` or ``"state"``.
"""

from __future__ import annotations

import torch
from torch import nn

from mist_torchrl import keys
from mist_torchrl.arguments import check_choice

__all__ = ["GATES", "MASKED_BELIEF", "MASKED_STATE", "MASK_GATE", "GatedMask", "cover_mask"]

MASKED_STATE, MASKED_BELIEF, MASK_GATE = keys.MASKED_STATE, keys.MASKED_BELIEF, keys.MASK_GATE
_COVERS = COVERS = ("both", "belief", "state")
GATES = ("paper", "coordinate", "block")


def cover_mask(state_dim: int, belief_dim: int, cover: str) -> torch.Tensor:
    """Boolean ``[state_dim + belief_dim]``: the coordinates of ``[state, belief]`` the mask covers."""
    check_choice("cover", cover, _COVERS)
    return torch.cat([torch.full((state_dim,), cover in ("both", "state")),
                      torch.full((belief_dim,), cover in ("both", "belief"))])


class _StraightThroughStep(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pre: torch.Tensor, temperature: float) -> torch.Tensor:
        ctx.save_for_backward(pre)
        ctx.temperature = temperature
        return (pre > 0).to(pre.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (pre,) = ctx.saved_tensors
        s = torch.sigmoid(pre / ctx.temperature)
        return grad * s * (1 - s) / ctx.temperature, None


class GatedMask(nn.Module):
    """Per-coordinate gated mask ``gate(s) * (exp(r_mag) * s + b_mag)`` over a ``dim``-vector.

    Args:
        dim: latent size.

    Keyword Args:
        temperature (float): width of the straight-through surrogate. Default: 0.1.
        init_open (float): initial ``b_gate`` (positive: every gate starts open). Default: 1.0.
        active (Tensor, optional): boolean ``[dim]``; coordinates outside it are passed through
            unmasked (gate fixed to 1) and never counted. Default: all coordinates are masked.
        gate (str): ``"paper"``: ``1(|s| + b_gate > 0)``, as in Appendix D.1 (the gate of a
            coordinate opens whenever ``|s|`` is large enough); ``"coordinate"``: ``1(b_gate > 0)``,
            one open/closed decision per coordinate, independent of the input; ``"block"``: one
            input-independent decision per group of coordinates (``groups``), for latents made of
            independent blocks (:func:`~mist_torchrl.world_model.make_independent_blocks`); the
            group's gate bias is the mean of its coordinates' ``b_gate``. Default: ``"paper"``.
        groups (Tensor, optional): long ``[dim]``, the group of each coordinate (``gate="block"`` only).

    Examples:
        >>> mask = GatedMask(4)
        >>> masked, gate = mask(torch.randn(2, 4))
        >>> gate.tolist()
        [[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]]
    """

    def __init__(self, dim: int, *, temperature: float = 0.1, init_open: float = 1.0,
                 active: torch.Tensor | None = None, gate: str = "paper", groups: torch.Tensor | None = None):
        super().__init__()
        check_choice("gate", gate, GATES)
        if (gate == "block") != (groups is not None):
            raise ValueError("gate='block' needs groups (the block of each coordinate), and only it takes them")
        self.gate = gate
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}")
        self.b_gate = nn.Parameter(torch.full((dim,), float(init_open)))
        self.r_mag = nn.Parameter(torch.zeros(dim))
        self.b_mag = nn.Parameter(torch.zeros(dim))
        self.temperature = temperature
        active = torch.ones(dim, dtype=torch.bool) if active is None else active.to(torch.bool).reshape(dim)
        self.register_buffer("active", active)
        if groups is not None:
            groups = torch.as_tensor(groups, dtype=torch.long).reshape(-1)
            if groups.numel() != dim:
                raise ValueError(f"groups has {groups.numel()} entries, expected dim={dim}")
            same = (groups[:, None] == groups[None, :]).float()
            self.register_buffer("group_average", same / same.sum(1, keepdim=True))

    def _check_size(self, latent: torch.Tensor) -> None:
        """A ``ValueError`` naming the sizes, before a bare broadcast error deeper in (shapes only: no device read)."""
        if latent.shape[-1] != self.b_gate.shape[0]:
            raise ValueError(f"GatedMask over {self.b_gate.shape[0]} coordinates got a latent of shape "
                             f"{tuple(latent.shape)}: over a world model's [state, belief] the last size must be "
                             f"state_dim + belief_dim, the sizes the MistStructure was built with")

    def _bias(self) -> torch.Tensor:
        return self.group_average @ self.b_gate if self.gate == "block" else self.b_gate

    def _folded_bias(self) -> torch.Tensor:
        """Gate bias with the uncovered coordinates folded in: +inf (always open) outside ``active``."""
        return torch.where(self.active, self._bias(), torch.full_like(self.b_gate, float("inf")))

    def pre_gate(self, latent: torch.Tensor) -> torch.Tensor:
        if self.gate == "paper":
            return latent.abs() + self.b_gate
        return self._bias().expand_as(latent)

    def forward(self, latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(masked latent, binary gate)``, both shaped like ``latent``."""
        # Uncovered coordinates: gate bias +inf (always open), magnitude the identity. Folding
        # ``active`` into the per-coordinate parameters keeps the batch-sized work to a few ops.
        self._check_size(latent)
        bias = self._folded_bias()
        scale = torch.where(self.active, torch.exp(self.r_mag), torch.ones_like(self.r_mag))
        shift = torch.where(self.active, self.b_mag, torch.zeros_like(self.b_mag))
        pre = latent.abs() + bias if self.gate == "paper" else bias.expand_as(latent)
        gate = _StraightThroughStep.apply(pre, self.temperature)
        return gate * torch.addcmul(shift, latent, scale), gate

    def _frozen_coefficients(self):
        """Detached ``(scale, shift, threshold, gate)`` of the current weights, recomputed only when they change.

        Paper gate: ``threshold = -bias`` (open where ``|s| > threshold``) and ``gate`` is ``None``.
        Input-independent gates: ``threshold`` is ``None``, ``gate`` is the fixed 0/1 gate, folded
        into ``scale`` and ``shift``. Inside ``torch.compile`` they are computed in the graph (a few
        fused ops on ``[D]``), not cached: the cache's check reads tensor values (``torch.equal``),
        which would break the graph at every call.
        """
        if torch.compiler.is_compiling():
            return self._coefficients_now()
        tracked = (self.b_gate, self.r_mag, self.b_mag, self.active)
        # Keyed on the weights' values, not their version counters: a weight sync into shared memory (TorchRL's
        # SharedMemWeightSyncScheme, a collector worker reading the learner's weights) writes them from another
        # process, which bumps no version counter here.
        cached = self.__dict__.get("_coefficients")
        if cached is not None and all(torch.equal(p, seen) for p, seen in zip(tracked, cached[0])):
            return cached[1]
        stamp = tuple(p.detach().clone() for p in tracked)
        coefficients = self._coefficients_now()
        self.__dict__["_coefficients"] = (stamp, coefficients)
        return coefficients

    def _coefficients_now(self):
        with torch.no_grad():
            bias = self._folded_bias()
            scale = torch.where(self.active, torch.exp(self.r_mag), torch.ones_like(self.r_mag))
            shift = torch.where(self.active, self.b_mag, torch.zeros_like(self.b_mag))
            if self.gate == "paper":
                return scale, shift, -bias, None
            open_ = (bias > 0).to(scale.dtype)
            return scale * open_, shift * open_, None, open_

    def frozen(self, latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` with the weights held fixed: the actor's and value's path (in imagination too).

        Same values as :meth:`forward`. No gradient reaches the weights, and the gradient to
        ``latent`` is the exact (almost-everywhere) derivative of the gated map, ``gate * scale``:
        the straight-through surrogate exists to train ``b_gate``, which these calls do not.
        The coefficients are computed once per weight update, so a call costs a handful of ops.
        """
        self._check_size(latent)
        scale, shift, threshold, fixed_gate = self._frozen_coefficients()
        if threshold is None:
            return torch.addcmul(shift, latent, scale), fixed_gate.to(latent.dtype).expand_as(latent)
        open_ = latent.abs() > threshold
        masked = torch.where(open_, torch.addcmul(shift, latent, scale), latent.new_zeros(()))
        return masked, open_.to(latent.dtype)

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_coefficients", None)  # derived from the weights; recomputed on demand
        return state

    def sparsity(self, latent: torch.Tensor) -> torch.Tensor:
        """Relaxed L1 of the gate: mean over the batch of ``sum sigmoid(pi / T)`` on active coordinates."""
        relaxed = torch.sigmoid(self.pre_gate(latent) / self.temperature) * self.active
        return relaxed.reshape(-1, relaxed.shape[-1]).sum(-1).mean()
