"""Factor units: a learned map of the latent to scalar units that each follow their own dynamics.

TorchRL's RSSM spreads every factor over every coordinate, so a coordinate mask over it cannot drop a
distractor (RESULTS.md, "The issue's table"). :class:`FactorUnits` gives the mask something it can cut:
``K`` scalar units ``u = E(s)`` of the (detached) latent ``s = [state, belief]``, trained by their own
objective (:meth:`FactorUnits.loss`), never by the structure losses:

- *completeness*: a decoder reads ``u`` back to the (layer-normalised) latent, so the units hold everything
  the latent holds;
- *independent mechanisms*: each unit has its own one-step model ``u_i' = u_i + f_i(u_i, a)`` that reads
  that unit and the action only, scored open loop over ``horizon`` steps of the replayed sequence (the
  targets are units too, so the encoder is pushed towards units that such a model can predict);
- every unit is standardised (zero mean, unit variance: batch statistics in the loss, their running average
  everywhere else, as batch normalisation does), so no unit can shrink to a predictable constant and the
  actor reads units of a fixed scale.

The intent: a unit that carries an uncontrollable factor (noise that no action and no other unit predicts)
cannot be predicted from itself and the action, so the mechanisms term should keep such factors apart
from the predictable ones, and the mask, trained by sufficiency and sparsity on the units, should close
the units the reward does not need. Two factors driven by the same action (a lamp moving with
``action:0`` as the agent does) are equally predictable, mixed or apart, so the units cannot separate
those. Measured in a full run on the default spec, the units stayed as entangled as the latent: open and
closed units alike held every factor (RESULTS.md, "Factor units"). It is a research switch, off by default.

The encoder is a plain MLP held as parameters, so the actor, the value and imagination can read the units
with its weights held fixed (``detach=True``) while the gradient still reaches the latent, as TorchRL's
dynamics backpropagation needs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["FactorUnits"]


def _uniform(*shape: int, fan_in: int) -> nn.Parameter:
    bound = 1.0 / fan_in ** 0.5
    return nn.Parameter(torch.empty(*shape).uniform_(-bound, bound))


class FactorUnits(nn.Module):
    """``units`` scalar units over a ``latent_dim`` latent, with per-unit dynamics (see the module docstring).

    Keyword Args:
        latent_dim (int): size of the latent ``[state, belief]``.
        units (int): number of units ``K``.
        action_dim (int): action size (the per-unit dynamics read the whole action).
        hidden (int): encoder and decoder width. Default: 256.
        dynamics_hidden (int): width of each unit's one-step model. Default: 16.
        horizon (int): open-loop steps the mechanisms term scores (capped by the sequence length). Default: 8.
        momentum (float): weight of each training batch in the running statistics. Default: 0.01.

    Examples:
        >>> units = FactorUnits(latent_dim=6, units=4, action_dim=2)
        >>> units(torch.randn(5, 6)).shape
        torch.Size([5, 4])
        >>> terms = units.loss(torch.randn(3, 10, 6), torch.randn(3, 10, 2))
        >>> sorted(terms)
        ['loss_units_dynamics', 'loss_units_reconstruction']
    """

    def __init__(self, *, latent_dim: int, units: int, action_dim: int, hidden: int = 256, dynamics_hidden: int = 16,
                 horizon: int = 8, momentum: float = 0.01):
        super().__init__()
        if not 0.0 < momentum <= 1.0:
            raise ValueError(f"FactorUnits: momentum must be in (0, 1], got {momentum!r}")
        self.momentum = momentum
        for name, value in (("latent_dim", latent_dim), ("units", units), ("action_dim", action_dim),
                            ("hidden", hidden), ("dynamics_hidden", dynamics_hidden), ("horizon", horizon)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"FactorUnits: {name} must be a positive integer, got {value!r}")
        self.latent_dim, self.units, self.action_dim, self.horizon = latent_dim, units, action_dim, horizon
        self.enc_w = nn.ParameterList([_uniform(hidden, latent_dim, fan_in=latent_dim),
                                       _uniform(hidden, hidden, fan_in=hidden), _uniform(units, hidden, fan_in=hidden)])
        self.enc_b = nn.ParameterList([nn.Parameter(torch.zeros(hidden)), nn.Parameter(torch.zeros(hidden)),
                                       nn.Parameter(torch.zeros(units))])
        self.decoder = nn.Sequential(nn.Linear(units, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                     nn.Linear(hidden, latent_dim))
        H, K = dynamics_hidden, units
        self.dyn_w1 = _uniform(K, 1 + action_dim, H, fan_in=1 + action_dim)
        self.dyn_b1 = nn.Parameter(torch.zeros(K, H))
        self.dyn_w2 = _uniform(K, H, H, fan_in=H)
        self.dyn_b2 = nn.Parameter(torch.zeros(K, H))
        self.dyn_w3 = nn.Parameter(torch.zeros(K, H))  # every unit starts as "stays where it is"
        self.dyn_b3 = nn.Parameter(torch.zeros(K))
        self.register_buffer("running_mean", torch.zeros(K))
        self.register_buffer("running_var", torch.ones(K))

    def forward(self, latent: torch.Tensor, *, detach: bool = False) -> torch.Tensor:
        """Units ``[.., K]`` of ``latent [.., latent_dim]``, standardised by the running statistics; ``detach``:
        the encoder's weights held fixed (the gradient still reaches ``latent``)."""
        raw = self._raw(latent, detach=detach)
        return (raw - self.running_mean.to(raw.dtype)) * torch.rsqrt(self.running_var.to(raw.dtype) + 1e-5)

    def _raw(self, latent: torch.Tensor, *, detach: bool = False) -> torch.Tensor:
        x = F.layer_norm(latent, latent.shape[-1:])
        last = len(self.enc_w) - 1
        for i, (w, b) in enumerate(zip(self.enc_w, self.enc_b)):
            if detach:
                w, b = w.detach(), b.detach()
            x = F.linear(x, w.to(x.dtype), b.to(x.dtype))
            if i < last:
                x = F.silu(x)
        return x

    def step(self, units: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Each unit's next value from itself and the action: ``u_i + f_i(u_i, a)``, ``[.., K]``."""
        a = action.to(units.dtype).unsqueeze(-2).expand(*units.shape, self.action_dim)
        x = torch.cat([units.unsqueeze(-1), a], -1)  # [.., K, 1 + A]
        x = F.silu(torch.einsum("...ki,kih->...kh", x, self.dyn_w1) + self.dyn_b1)
        x = F.silu(torch.einsum("...ki,kih->...kh", x, self.dyn_w2) + self.dyn_b2)
        return units + (x * self.dyn_w3).sum(-1) + self.dyn_b3

    def loss(self, latent: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """The units' own objective on replayed sequences: ``latent [B, T, latent_dim]`` (detached by the
        caller), ``action [B, T, A]`` (``action[t]`` leads from row ``t - 1`` to row ``t``, as the structure
        loss's multi-step sufficiency reads them). The units are standardised by this batch's statistics, which
        also update the running ones. Returns ``loss_units_reconstruction`` (decoder MSE on the layer-normalised
        latent) and ``loss_units_dynamics`` (open-loop per-unit MSE over the horizon)."""
        if latent.ndim < 3:
            raise ValueError(f"FactorUnits.loss reads [batch, time, latent_dim] sequences, got shape {tuple(latent.shape)}")
        raw = self._raw(latent)
        flat = raw.reshape(-1, self.units)
        mean, var = flat.mean(0), flat.var(0, unbiased=False)
        if self.training:
            with torch.no_grad():
                self.running_mean.lerp_(mean.detach().to(self.running_mean.dtype), self.momentum)
                self.running_var.lerp_(var.detach().to(self.running_var.dtype), self.momentum)
        u = (raw - mean) * torch.rsqrt(var + 1e-5)
        target = F.layer_norm(latent, latent.shape[-1:])
        reconstruction = (self.decoder(u) - target).pow(2).mean()
        horizon = min(self.horizon, u.shape[-2] - 1)
        x, errors = u, []
        for lead in range(1, horizon + 1):
            x = self.step(x[..., :-1, :], action[..., lead:, :])
            errors.append((x - u[..., lead:, :]).pow(2).mean())
        dynamics = torch.stack(errors).mean() if errors else u.new_zeros(())
        return {"loss_units_reconstruction": reconstruction, "loss_units_dynamics": dynamics}
