"""R^2 probes of learned latents against ground-truth factors (paper Appendix D.6).

Freeze everything, encode rollouts whose factor configurations are drawn at
random, fit a two-layer MLP (128 hidden) from a group of latent coordinates to
the factors on 40% of the samples, and score R^2 per factor on the other 60%.
Continuous factors only (the built-in POMDP has no categorical factors).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mist_torchrl import keys

__all__ = ["collect_latents", "f1_score", "kept_factors", "probe_r2"]


def probe_r2(
    latent: torch.Tensor,
    factors: torch.Tensor,
    *,
    names: list[str] | tuple[str, ...] | None = None,
    hidden: int = 128,
    train_fraction: float = 0.4,
    steps: int = 1500,
    lr: float = 3e-3,
    seed: int = 0,
) -> dict[str, float]:
    """Held-out R^2 of each factor predicted from ``latent`` by a 2-layer MLP.

    Args:
        latent: ``[N, D]`` features (a group of latent coordinates; ``D`` may be 0,
            which scores every factor at R^2 = 0). Coordinates constant on the fitting split
            are dropped; standardised inputs are clipped to ``[-10, 10]``.
        factors: ``[N, F]`` ground truth.
        names: factor names (default ``"0"``, ``"1"``, ...).

    Returns:
        ``{name: R^2}`` on the held-out ``1 - train_fraction`` of the samples.

    Examples:
        >>> x = torch.randn(2000, 3)
        >>> r2 = probe_r2(x, torch.stack([x[:, 0] ** 2, torch.randn(2000)], -1), names=["sq", "noise"], steps=300)
        >>> r2["sq"] > 0.8 and r2["noise"] < 0.1
        True
    """
    if latent.ndim != 2 or factors.ndim != 2 or latent.shape[0] != factors.shape[0]:
        raise ValueError(f"expected latent [N, D] and factors [N, F], got {tuple(latent.shape)}, {tuple(factors.shape)}")
    if not 0.0 < train_fraction < 1.0:
        raise ValueError(f"train_fraction must be in (0, 1), got {train_fraction}")
    n, num_factors = factors.shape
    names = [str(i) for i in range(num_factors)] if names is None else list(names)
    if len(names) != num_factors:
        raise ValueError(f"{len(names)} names for {num_factors} factors")
    g = torch.Generator().manual_seed(seed)
    order = torch.randperm(n, generator=g)
    cut = int(train_fraction * n)
    train, test = order[:cut], order[cut:]
    latent, factors = latent.detach().float().cpu(), factors.detach().float().cpu()
    # A coordinate that is constant on the fitting split teaches the probe nothing, and scaling it
    # by a near-zero std would blow up the held-out predictions wherever it moves (a gated
    # coordinate that is almost always closed): drop such coordinates and clip the rest.
    x_std = latent[train].std(0) if cut > 1 else torch.zeros(latent.shape[1])
    varying = x_std > 1e-4
    if not bool(varying.any()):
        return {name: 0.0 for name in names}
    latent, x_std = latent[:, varying], x_std[varying]
    x_mean = latent[train].mean(0)
    y_mean, y_std = factors[train].mean(0), factors[train].std(0).clamp_min(1e-6)
    x = ((latent - x_mean) / x_std).clamp(-10.0, 10.0)
    y = (factors - y_mean) / y_std
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        net = nn.Sequential(nn.Linear(x.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                            nn.Linear(hidden, num_factors))
        opt = torch.optim.Adam(net.parameters(), lr=lr)
        batch = min(1024, cut)
        for _ in range(steps):
            idx = train[torch.randint(cut, (batch,), generator=g)]
            loss = (net(x[idx]) - y[idx]).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            pred = net(x[test])
    residual = (pred - y[test]).square().sum(0)
    total = (y[test] - y[test].mean(0)).square().sum(0).clamp_min(1e-12)
    return {name: float(1.0 - r / t) for name, r, t in zip(names, residual, total)}


@torch.no_grad()
def collect_latents(env: EnvBase, policy, *, steps: int, latent_keys=(keys.STATE, keys.BELIEF),
                    exploration: ExplorationType = ExplorationType.RANDOM) -> tuple[TensorDictBase, torch.Tensor]:
    """Roll ``policy`` in ``env`` from fresh random resets; return per-step latents and true factors.

    Returns:
        ``(latents, factors)``: a ``[N]`` tensordict holding ``latent_keys`` as read by the
        policy at each step, and the ``[N, F]`` ground-truth factors of the same steps.
    """
    with set_exploration_type(exploration):
        rollout = env.rollout(max_steps=steps, policy=policy, break_when_any_done=False)
    flat = rollout.reshape(-1)
    return flat.select(*latent_keys), flat.get(keys.STATE_FACTORS)


def kept_factors(r2_masked: dict[str, float], *, threshold: float = 0.5) -> list[str]:
    """Factors the masked latent still encodes: masked R^2 at least ``threshold``."""
    return [name for name, r2 in r2_masked.items() if r2 >= threshold]


def f1_score(predicted, truth) -> float:
    """F1 of a predicted factor set against the true one (1.0 when both are empty)."""
    predicted, truth = set(predicted), set(truth)
    if not predicted and not truth:
        return 1.0
    tp = len(predicted & truth)
    return 0.0 if tp == 0 else 2 * tp / (len(predicted) + len(truth))
