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


def _split(n: int, train_fraction: float, groups: torch.Tensor | None,
           g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Fitting and held-out sample indices (whole groups when ``groups`` is given), and ``groups`` flattened."""
    if groups is None:
        order = torch.randperm(n, generator=g)
        cut = int(train_fraction * n)
        return order[:cut], order[cut:], None
    groups = torch.as_tensor(groups).reshape(-1)
    if groups.numel() != n:
        raise ValueError(f"groups has {groups.numel()} entries for {n} samples")
    labels = groups.unique()
    if labels.numel() < 2:
        raise ValueError(f"groups must name at least 2 groups (episodes) to split by, got {labels.numel()}")
    shuffled = labels[torch.randperm(labels.numel(), generator=g)]
    n_fit = min(max(int(round(train_fraction * labels.numel())), 1), labels.numel() - 1)
    fit = torch.isin(groups, shuffled[:n_fit])
    return fit.nonzero().squeeze(-1), (~fit).nonzero().squeeze(-1), groups


def _validation_split(train: torch.Tensor, groups: torch.Tensor | None,
                      g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``train`` split into ``(validation, fit)`` indices, a quarter (of the groups) for validation.

    The validation part stops the fit at its best loss: coordinates that carry only noise (one-hot
    samples, closed gates) then cost the probe nothing, where a fixed number of steps lets it overfit them.
    """
    if groups is None:
        n_val = max(train.numel() // 4, 1)
        val, fit_idx = train[:n_val], train[n_val:]
    else:
        fit_groups = groups[train].unique()
        fit_groups = fit_groups[torch.randperm(fit_groups.numel(), generator=g)]
        n_val = max(fit_groups.numel() // 4, 1) if fit_groups.numel() > 1 else 0
        in_val = torch.isin(groups[train], fit_groups[:n_val])
        val, fit_idx = train[in_val], train[~in_val]
    if fit_idx.numel() < 2 or val.numel() == 0:
        val, fit_idx = train, train
    return val, fit_idx


def _fit_and_predict(x: torch.Tensor, y: torch.Tensor, fit_idx: torch.Tensor, val: torch.Tensor,
                     test: torch.Tensor, *, hidden: int, steps: int, lr: float, weight_decay: float,
                     seed: int, g: torch.Generator) -> torch.Tensor:
    """Fit the MLP probe on ``fit_idx`` and predict ``test``, each factor by the weights best on its own
    validation loss (checked every 50 steps); the global RNG is left as it was."""
    num_factors = y.shape[1]
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        net = nn.Sequential(nn.Linear(x.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                            nn.Linear(hidden, num_factors))
        opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
        batch = min(1024, fit_idx.numel())
        best, best_state = float("inf"), None
        for step in range(steps + 1):
            if step % 50 == 0 or step == steps:
                with torch.no_grad():
                    val_loss = (net(x[val]) - y[val]).square().mean(0)  # per factor
                if best_state is None:
                    best, best_state = val_loss.clone(), [[p.detach().clone() for p in net.parameters()]] * num_factors
                else:
                    better = val_loss < best
                    best = torch.where(better, val_loss, best)
                    current = [p.detach().clone() for p in net.parameters()]
                    best_state = [current if b else old for b, old in zip(better.tolist(), best_state)]
            if step == steps:
                break
            idx = fit_idx[torch.randint(fit_idx.numel(), (batch,), generator=g)]
            loss = (net(x[idx]) - y[idx]).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            # each factor is scored by the weights that were best on its own validation loss
            columns = []
            for f, params in enumerate(best_state):
                for p, value in zip(net.parameters(), params):
                    p.copy_(value)
                columns.append(net(x[test])[:, f])
            return torch.stack(columns, -1)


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
    groups: torch.Tensor | None = None,
    weight_decay: float = 1e-4,
) -> dict[str, float]:
    """Held-out R^2 of each factor predicted from ``latent`` by a 2-layer MLP.

    Args:
        latent: ``[N, D]`` features (a group of latent coordinates; ``D`` may be 0,
            which scores every varying factor at R^2 = 0). Coordinates constant on the fitting split
            are dropped; standardised inputs are clipped to ``[-10, 10]``.
        factors: ``[N, F]`` ground truth.
        names: factor names (default ``"0"``, ``"1"``, ...).
        groups: ``[N]`` integer group of each sample (the episode it comes from). When given, the
            split is by group: every sample of an episode is either fitted or held out. Without it,
            steps of one episode land on both sides, and a flexible probe can read a factor that is
            constant within an episode (a goal, a size) as an episode *label* and look up any other
            factor of that episode from it, which scores a distractor as encoded when it is not.
        weight_decay: Adam weight decay of the probe (a little regularisation against many weakly
            informative coordinates).

    Returns:
        ``{name: R^2}`` on the held-out ``1 - train_fraction`` of the samples; ``nan`` for a factor that is
        constant there (nothing to explain).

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
    train, test, groups = _split(n, train_fraction, groups, g)
    latent, factors = latent.detach().float().cpu(), factors.detach().float().cpu()
    # A factor that does not vary on the held-out split (a size no episode changes) has no variance to
    # explain: its R^2 is undefined (NaN), where 1 - residual / ~0 would print as a huge negative number.
    held = factors[test]
    flat = (held.std(0) <= 1e-6 * (1.0 + held.abs().mean(0))).tolist()
    nothing_to_fit = {name: float("nan") if c else 0.0 for name, c in zip(names, flat)}
    if latent.shape[1] == 0 or train.numel() < 2:
        return nothing_to_fit
    val, fit_idx = _validation_split(train, groups, g)
    # A coordinate that is constant on the fitting split teaches the probe nothing, and scaling it
    # by a near-zero std would blow up the held-out predictions wherever it moves (a gated
    # coordinate that is almost always closed): drop such coordinates and clip the rest.
    x_std = latent[fit_idx].std(0)
    varying = x_std > 1e-4
    if not bool(varying.any()):
        return nothing_to_fit
    latent, x_std = latent[:, varying], x_std[varying]
    x_mean = latent[fit_idx].mean(0)
    y_mean, y_std = factors[fit_idx].mean(0), factors[fit_idx].std(0).clamp_min(1e-6)
    x = ((latent - x_mean) / x_std).clamp(-10.0, 10.0)
    y = (factors - y_mean) / y_std
    pred = _fit_and_predict(x, y, fit_idx, val, test, hidden=hidden, steps=steps, lr=lr, weight_decay=weight_decay,
                            seed=seed, g=g)
    residual = (pred - y[test]).square().sum(0)
    total = (y[test] - y[test].mean(0)).square().sum(0).clamp_min(1e-12)
    return {name: float("nan") if c else float(1.0 - r / t) for name, r, t, c in zip(names, residual, total, flat)}


@torch.no_grad()
def collect_latents(env: EnvBase, policy, *, steps: int, latent_keys=(keys.STATE, keys.BELIEF),
                    exploration: ExplorationType = ExplorationType.RANDOM) -> tuple[TensorDictBase, torch.Tensor]:
    """Roll ``policy`` in ``env`` from fresh random resets; return per-step latents and true factors.

    Returns:
        ``(latents, factors)``: a ``[N]`` tensordict holding ``latent_keys`` as read by the
        policy at each step plus ``"episode"`` (the batched env each step comes from: pass it as
        :func:`probe_r2`'s ``groups``), and the ``[N, F]`` ground-truth factors of the same steps.
    """
    with set_exploration_type(exploration):
        rollout = env.rollout(max_steps=steps, policy=policy, break_when_any_done=False, auto_cast_to_device=True)
    rollout = rollout.cpu()
    episode = torch.arange(rollout.shape[0]).reshape(-1, *([1] * (rollout.ndim - 1))).expand(rollout.shape)
    rollout.set("episode", episode.clone())
    flat = rollout.reshape(-1)
    return flat.select(*latent_keys, "episode"), flat.get(keys.STATE_FACTORS)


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
