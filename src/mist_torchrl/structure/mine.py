"""MINE: mutual-information neural estimation (Belghazi et al., 2018, https://arxiv.org/abs/1801.04062).

The Donsker-Varadhan lower bound

    I(X; Y) >= E_P[T(x, y)] - log E_Q[exp T(x, y')]

with ``P`` the joint and ``Q`` the product of marginals (``y'`` shuffled across
the batch). The plain minibatch gradient of the log term is biased; MINE
replaces its denominator ``E_Q[exp T]`` by an exponential moving average. Here
the average is kept in log space, and the training surrogate

    E_P[T] - exp(logmeanexp(T_Q) - sg(log_ema))

has exactly the bias-corrected gradient ``grad E_P[T] - grad E_Q[exp T] / ema``
while never exponentiating an unbounded value.

``num_shuffles`` draws several independent shuffles of ``y`` per batch, so the
marginal term sees ``num_shuffles * batch`` pairs: the DV estimate from ``n``
marginal samples cannot exceed about ``log n`` nats, which is what caps MINE on
large mutual information at a given batch size.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["MINE", "MINEStatistics", "gaussian_mi"]


def gaussian_mi(dim: int, rho: float) -> float:
    """True MI (nats) of ``dim`` independent pairs of unit Gaussians with correlation ``rho``."""
    return -0.5 * dim * math.log(1.0 - rho**2)


class MINEStatistics(nn.Module):
    """Statistics network ``T(x, y)``: an ELU MLP on ``[x, y]`` returning one scalar."""

    def __init__(self, x_dim: int, y_dim: int, *, hidden: int = 256, depth: int = 2):
        super().__init__()
        layers: list[nn.Module] = []
        width = x_dim + y_dim
        for _ in range(depth):
            layers += [nn.Linear(width, hidden), nn.ELU()]
            width = hidden
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, y], -1)).squeeze(-1)


def _logmeanexp(values: torch.Tensor) -> torch.Tensor:
    return torch.logsumexp(values.reshape(-1), 0) - math.log(values.numel())


class MINE(nn.Module):
    """EMA bias-corrected MINE estimator of ``I(X; Y)`` over a batch ``x [N, dx]``, ``y [N, dy]``.

    Args:
        x_dim, y_dim: feature sizes.

    Keyword Args:
        hidden (int): statistics-network width. Default: 256.
        depth (int): hidden layers. Default: 2.
        ema_rate (float): moving-average rate of ``E_Q[exp T]``, in ``(0, 1]``. Default: 0.01.
        num_shuffles (int): independent shuffles of ``y`` for the marginal term. Default: 1.

    ``forward`` returns ``(surrogate, estimate)``: maximise ``surrogate`` (it has the
    bias-corrected gradient); ``estimate`` is the detached DV bound on this batch.

    Examples:
        >>> mine = MINE(1, 1)
        >>> x = torch.randn(256, 1); y = 0.9 * x + (1 - 0.81) ** 0.5 * torch.randn(256, 1)
        >>> surrogate, estimate = mine(x, y)
        >>> surrogate.requires_grad, estimate.requires_grad
        (True, False)
    """

    def __init__(
        self, x_dim: int, y_dim: int, *, hidden: int = 256, depth: int = 2, ema_rate: float = 0.01,
        num_shuffles: int = 1,
    ):
        super().__init__()
        for name, value in (("x_dim", x_dim), ("y_dim", y_dim), ("hidden", hidden), ("depth", depth),
                            ("num_shuffles", num_shuffles)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not 0.0 < ema_rate <= 1.0:
            raise ValueError(f"ema_rate must be in (0, 1], got {ema_rate!r}")
        self.statistics = MINEStatistics(x_dim, y_dim, hidden=hidden, depth=depth)
        self.ema_rate = ema_rate
        self.num_shuffles = num_shuffles
        self.register_buffer("log_ema", torch.tensor(float("nan")))

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if x.shape[0] != y.shape[0] or x.shape[0] < 2:
            raise ValueError(f"x and y need the same batch size >= 2, got {x.shape[0]} and {y.shape[0]}")
        n = x.shape[0]
        perms = torch.stack([torch.randperm(n, device=x.device) for _ in range(self.num_shuffles)]).reshape(-1)
        # Joint and shuffled pairs through the statistics network in one batch.
        scores = self.statistics(x.repeat(self.num_shuffles + 1, 1), torch.cat([y, y[perms]]))
        joint = scores[:n].mean()
        log_marginal = _logmeanexp(scores[n:])
        if self.training:
            with torch.no_grad():
                current = log_marginal.detach()
                if torch.isnan(self.log_ema) or self.ema_rate == 1.0:
                    self.log_ema.copy_(current)
                else:  # log((1 - r) * ema + r * current)
                    self.log_ema.copy_(torch.logaddexp(self.log_ema + math.log1p(-self.ema_rate),
                                                       current + math.log(self.ema_rate)))
        surrogate = joint - torch.exp(log_marginal - self.log_ema.detach())
        return surrogate, (joint - log_marginal).detach()

    @torch.no_grad()
    def estimate(self, x: torch.Tensor, y: torch.Tensor, *, chunk: int = 65536) -> float:
        """DV bound on a (large) evaluation set, one shuffle, in chunks; no state change."""
        n = x.shape[0]
        perm = torch.randperm(n, device=x.device)
        joint = torch.cat([self.statistics(x[i:i + chunk], y[i:i + chunk]) for i in range(0, n, chunk)])
        marg = torch.cat([self.statistics(x[i:i + chunk], y[perm[i:i + chunk]]) for i in range(0, n, chunk)])
        return (joint.mean() - _logmeanexp(marg)).item()
