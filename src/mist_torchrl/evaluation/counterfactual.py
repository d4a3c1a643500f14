"""Denoised MDP's counterfactual check on a parted latent: decode with some parts held at their first-step values.

On a latent of parts (``latent="denoised"``: ``x``, ``y``, ``z``; ``latent="repo"``: ``x``, ``z``) the decoder reads
every part. Holding ``y`` and ``z`` at their values on an episode's first step while ``x`` moves on shows what ``x``
alone carries into the observation: a factor whose observed motion survives lives in ``x``; one that freezes lives
in the held parts. Wang et al. (2022) show it as images; here each factor is read back from the decoded observations
by an MLP probe fitted on the true observations (observation -> factor, split by episode as every probe here), and
its *survival* is the slope of its change since the episode's start in the held decode on its change in the full
decode (1: the factor moves as in the full decode, 0: frozen; ``None`` for a factor that barely changes within an
episode, a goal say, where there is no motion to survive: :func:`survival_slopes`).
"""

from __future__ import annotations

import torch

from mist_torchrl import keys
from mist_torchrl.evaluation.probes import _fit_and_predict, _split, _validation_split

__all__ = ["counterfactual_survival", "decoder_of", "episode_starts", "held_latent", "survival_slopes"]


def decoder_of(parts):
    """The observation decoder of ``parts.world_model`` (``(state, belief) -> observation``): the module writing
    ``("next", "reco_" + obs_key)``."""
    target = ("next", "reco_" + parts.obs_key)
    for module in parts.world_model.module:
        if target in getattr(module, "out_keys", ()):
            return module.module
    raise ValueError(f"parts.world_model has no module writing {target}")


def episode_starts(episode: torch.Tensor) -> torch.Tensor:
    """``[N]`` index of each row's episode start: the first row of its ``episode`` label (rows of an episode in
    time order, as :func:`~mist_torchrl.evaluation.probes.collect_latents` returns them)."""
    labels, inverse = torch.unique(episode.reshape(-1), return_inverse=True)
    rows = torch.arange(inverse.numel())
    first = torch.full((labels.numel(),), inverse.numel(), dtype=torch.long).scatter_reduce(0, inverse, rows, "amin")
    return first[inverse]


def held_latent(layout, state: torch.Tensor, belief: torch.Tensor, starts: torch.Tensor,
                hold: tuple[str, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(state, belief)`` with the parts in ``hold`` (their ``z`` and ``h``) replaced, row by row, by their values
    at the row's episode start (``starts``, :func:`episode_starts`); the other parts as they are."""
    unknown = sorted(set(hold) - set(layout.parts))
    if unknown:
        raise ValueError(f"hold names {unknown}, not parts of the latent; its parts: {', '.join(layout.parts)}")
    split = layout.split(state, belief)
    kept = [(s[starts], h[starts]) if part in hold else (s, h) for part, (s, h) in split.items()]
    return torch.cat([s for s, _ in kept], -1), torch.cat([h for _, h in kept], -1)


def survival_slopes(full: torch.Tensor, held: torch.Tensor, starts: torch.Tensor, names, *,
                    min_motion: float = 0.01) -> dict[str, float | None]:
    """Per column of ``[N, F]`` readings: the least-squares slope of ``held``'s change since the episode start on
    ``full``'s (``sum(d_held * d_full) / sum(d_full ** 2)``); ``None`` where ``full`` barely changes within an
    episode: its mean squared change since the start below ``min_motion`` of its variance over all rows (a factor
    fixed for the episode, a goal, whose readings move by the decode's and the probe's noise alone)."""
    d_full, d_held = full - full[starts], held - held[starts]
    motion = d_full.square().sum(0)
    slopes = (d_held * d_full).sum(0) / motion.clamp_min(1e-12)
    moving = d_full.square().mean(0) > min_motion * full.var(0, unbiased=False).clamp_min(1e-12)
    return {name: (float(s) if bool(m) else None) for name, s, m in zip(names, slopes, moving)}


@torch.no_grad()
def _decode(decoder, state: torch.Tensor, belief: torch.Tensor, device) -> torch.Tensor:
    return torch.cat([decoder(s.to(device), h.to(device)).float().cpu()
                      for s, h in zip(state.split(4096), belief.split(4096))])


def counterfactual_survival(parts, latents, factors: torch.Tensor, *, names, hold: tuple[str, ...] | None = None,
                            seed: int = 0, steps: int = 1500, train_fraction: float = 0.4,
                            device: torch.device | str = "cpu") -> dict:
    """Denoised MDP's counterfactual check (module docstring) on the probe rollouts of
    :func:`~mist_torchrl.evaluation.report.structure_report`.

    Args:
        parts: an agent on a parted latent (``parts.latent_layout`` set) with a vector observation decoder.
        latents: ``[N]`` rows holding ``state`` (the sample the policy drew), ``belief``, the observation and
            ``"episode"`` (:func:`~mist_torchrl.evaluation.probes.collect_latents`); ``factors`` ``[N, F]``.
        hold: the parts held at their first-step values (default: every part but ``x``).
        seed, steps, train_fraction: the observation probe's (split by episode; the held-out episodes are scored).

    Returns:
        ``{"held": [...], "survival": factor -> slope or None, "observation_probe_r2": factor -> R^2}``: the
        probe's R^2 on the held-out true observations says how far its readings of the decodes can be trusted.
    """
    layout = parts.latent_layout
    if layout is None:
        raise ValueError("counterfactual_survival needs a parted latent (latent=denoised or repo); this one is stock")
    hold = tuple(p for p in layout.parts if p != "x") if hold is None else tuple(hold)
    names = list(names)
    state, belief = latents.get(keys.STATE).float(), latents.get(keys.BELIEF).float()
    observation, episode = latents.get(parts.obs_key).float(), latents.get("episode").reshape(-1)
    if observation.ndim != 2:
        raise ValueError(f"counterfactual_survival reads vector observations, got shape {tuple(observation.shape)}")
    starts = episode_starts(episode)
    decoder = decoder_of(parts)
    full = _decode(decoder, state, belief, device)
    held = _decode(decoder, *held_latent(layout, state, belief, starts, hold), device)

    # observation -> factors, fitted on the true observations of the fitting episodes; the held-out episodes'
    # true observations score it, their decodes are read by it.
    n = observation.shape[0]
    g = torch.Generator().manual_seed(seed)
    train, test, groups = _split(n, train_fraction, episode, g)
    val, fit_idx = _validation_split(train, groups, g)
    # Observation coordinates constant on the fitting split (padding, say) are dropped, as probe_r2 drops them: a
    # decode that is near but not at the constant would otherwise be read through a near-zero scale.
    x_std = observation[fit_idx].std(0)
    varying = x_std > 1e-4
    observation, full, held, x_std = observation[:, varying], full[:, varying], held[:, varying], x_std[varying]
    x_mean = observation[fit_idx].mean(0)
    y_mean, y_std = factors[fit_idx].mean(0), factors[fit_idx].std(0).clamp_min(1e-6)
    inputs = ((torch.cat([observation, full, held]) - x_mean) / x_std).clamp(-10.0, 10.0)
    targets = torch.cat([(factors.float() - y_mean) / y_std, torch.zeros(2 * n, factors.shape[1])])
    read = _fit_and_predict(inputs, targets, fit_idx, val, torch.cat([test, test + n, test + 2 * n]), hidden=128,
                            steps=steps, lr=3e-3, weight_decay=1e-4, seed=seed, g=g)
    on_true, on_full, on_held = read.split(test.numel())
    truth = targets[test]
    r2 = 1.0 - (on_true - truth).square().sum(0) / (truth - truth.mean(0)).square().sum(0).clamp_min(1e-12)
    # Rows of the held-out episodes, their starts re-indexed into them (every start of a held-out row is held out).
    position = torch.full((n,), -1, dtype=torch.long)
    position[test] = torch.arange(test.numel())
    return {"held": list(hold), "survival": survival_slopes(on_full, on_held, position[starts[test]], names),
            "observation_probe_r2": {name: float(v) for name, v in zip(names, r2)}}
