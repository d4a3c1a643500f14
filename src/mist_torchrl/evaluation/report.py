"""The end-of-run structure report: R^2 probes of the latent, the mask and its parts, and the plots.

:func:`structure_report` is what ``mist_dreamer.py`` prints and stores at the end of a run; any
recipe holding a :class:`~mist_torchrl.world_model.DreamerV3Parts` can call it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import ProbabilisticTensorDictModule

from mist_torchrl import keys
from mist_torchrl.envs.spec import statistic_names, statistic_values
from mist_torchrl.evaluation.counterfactual import counterfactual_survival
from mist_torchrl.evaluation.probes import collect_latents, f1_score, kept_factors, probe_r2

__all__ = ["actor_inputs", "plot_active_fraction", "plot_curve", "plot_r2_matrix", "r2_table", "statistic_probes",
           "statistic_table", "structure_report"]

#: The ``statistic_note`` of a suite whose reward statistic is unknown.
STATISTIC_NOTE = "the reward statistic is known for the factored POMDP only; statistic_r2 is null"


@torch.no_grad()
def actor_inputs(parts, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
    """The features ``[.., D]`` the actor network reads from ``state`` / ``belief``.

    ``parts.actor``'s own modules in front of its network run on ``{state, belief}`` (with a structure: the
    frozen mask, writing ``mist_state`` / ``mist_belief``), and the network's ``in_keys`` are concatenated in
    order, as the network concatenates them. The value network reads the same keys through the same mask
    (:func:`~mist_torchrl.world_model.dreamer.make_actor_value`). ``state`` is the sampled ``z`` the policy
    drew, not its posterior probabilities.
    """
    modules = list(parts.actor.module)
    head = next((i for i, m in enumerate(modules) if isinstance(m, ProbabilisticTensorDictModule)), None)
    if head is None or head == 0:
        raise ValueError("parts.actor has no network in front of its action distribution")
    td = TensorDict({keys.STATE: state, keys.BELIEF: belief}, batch_size=state.shape[:-1])
    for module in modules[: head - 1]:
        td = module(td)
    return torch.cat([td.get(k) for k in modules[head - 1].in_keys], -1)


def structure_report(parts, make_probe_env: Callable[[int], object], *, episodes: int, per_round: int, steps: int,
                     seed: int = 0, device: torch.device | str = "cpu", probe_steps: int = 1500) -> dict:
    """Probe what the latent, and the MIST states, hold about each true factor.

    Args:
        parts: the trained agent (:class:`~mist_torchrl.world_model.DreamerV3Parts`).
        make_probe_env: ``num_envs -> env`` with the recurrent primer of ``parts`` and ``state_factors``
            (random factor configurations); called once, the env is closed afterwards.
        episodes: probe episodes in all, collected ``per_round`` at a time with ``parts.policy``.
        steps: steps per episode. ``seed``: the probes' split and initialisation.
        probe_steps: optimisation steps of each probe fit (:func:`~mist_torchrl.evaluation.probes.probe_r2`'s
            ``steps``; fewer fit faster and score lower where the probe has not converged).

    Returns:
        ``factor_r2_full`` (factor -> R^2 from the full latent ``[posterior probabilities of z, h]``) and
        ``factor_r2_masked`` (from exactly what the actor and value read, :func:`actor_inputs`: the masked
        ``[z, h]`` with ``z`` the sample the policy drew; ``None`` without a structure), ``kept_factors``,
        ``mask_f1`` (``None`` where the true MIST set is unknown), ``mask_active_dims`` (coordinates open on
        more than half the samples), ``statistic_r2`` / ``statistic_r2_full`` (reward statistic coordinate ->
        R^2, from what the actor reads, on plain DreamerV3 too, and from the full latent; ``None`` where
        the suite's reward statistic is unknown, with ``statistic_note`` saying so) and ``r2_rows`` (latent
        group -> factor -> R^2: full, masked, open / closed coordinates, z, h, blocks). ``factor_r2_parts``
        (``latent="denoised"`` / ``"repo"``): part name -> factor -> R^2 from that part's ``[z probabilities, h]``;
        ``None`` on the stock latent. ``counterfactual`` (a parted latent, vector observations): Denoised MDP's
        check, each factor's survival in the decode with every part but ``x`` held at its first-step values
        (:func:`~mist_torchrl.evaluation.counterfactual.counterfactual_survival`); ``None`` otherwise. There the open / closed rows are over the coordinates the structure covers (the parts
        the actor reads).
    """
    probe_env = make_probe_env(per_round)
    try:
        obs_key = parts.obs_key
        rounds = [collect_latents(probe_env, parts.policy, steps=steps, latent_keys=(keys.STATE, keys.BELIEF, obs_key))
                  for _ in range(math.ceil(episodes / per_round))]
        info = probe_env.suite_info
    finally:
        probe_env.close()
    for i, r in enumerate(rounds):  # episode ids distinct across rounds
        r[0].set("episode", r[0].get("episode") + i * per_round)
    latents = torch.cat([r[0] for r in rounds]) if len(rounds) > 1 else rounds[0][0]
    factors = torch.cat([r[1] for r in rounds])
    state, belief, episode = latents.get(keys.STATE), latents.get(keys.BELIEF), latents.get("episode")
    # z is probed through its posterior class probabilities: a one-hot sample carries the same
    # information plus sampling noise that a probe fitted on few episodes overfits to.
    with torch.no_grad():
        probs = torch.cat([parts.posterior_probs(chunk_obs.to(device), chunk_belief.to(device)).cpu()
                           for chunk_obs, chunk_belief in zip(latents.get(obs_key).split(4096), belief.split(4096))])
    full = torch.cat([probs, belief], -1)
    names = list(info.factor_names)

    # What the actor and the value read: the masked latent of the sampled z and h, as the policy saw them.
    actor = torch.cat([actor_inputs(parts, chunk_state.to(device), chunk_belief.to(device)).cpu()
                       for chunk_state, chunk_belief in zip(state.split(4096), belief.split(4096))])

    def probe(features):
        return probe_r2(features, factors, names=names, seed=seed, groups=episode, steps=probe_steps)

    out = {"factor_r2_full": probe(full), "factor_r2_masked": None, "kept_factors": None, "mask_f1": None,
           "mask_active_dims": None, "factor_r2_parts": None, "counterfactual": None}
    rows = {"full latent": out["factor_r2_full"]}
    layout = getattr(parts, "latent_layout", None)
    if layout is not None:  # latent="denoised": each part probed from its own [z probabilities, h]
        split, split_probs = layout.split(state, belief), layout.split_probs(probs)
        out["factor_r2_parts"] = {part: probe(torch.cat([split_probs[part], split[part][1]], -1))
                                  for part in layout.parts}
        rows.update({f"part {part}": r2 for part, r2 in out["factor_r2_parts"].items()})
        if latents.get(obs_key).ndim == 2:  # Denoised MDP's check: decode with every part but x held
            out["counterfactual"] = counterfactual_survival(parts, latents, factors, names=names, seed=seed,
                                                            steps=probe_steps, device=device)
    if parts.structure is not None:
        # The structure's coordinates: the whole latent, or the parts the actor reads of a denoised one.
        view_state, view_belief = (parts.actor_view(state, belief) if layout is not None else (state, belief))
        view_full = full if layout is None else torch.cat(parts.actor_view(probs, belief), -1)
        with torch.no_grad():
            _, gate = parts.structure.masked(view_state.to(device), view_belief.to(device))
        gate = gate.cpu()
        open_dims = gate.float().mean(0) > 0.5
        masked = probe(actor)
        kept = kept_factors(masked)
        out.update(factor_r2_masked=masked, kept_factors=kept, mask_active_dims=int(open_dims.sum()),
                   mask_f1=f1_score(kept, info.mist_factors) if info.mist_factors is not None else None)
        rows["masked latent"] = masked
        rows["open coordinates"] = probe(view_full[:, open_dims])
        rows["closed coordinates"] = probe(view_full[:, ~open_dims])
    rows["state (z)"] = probe(probs)
    rows["belief (h)"] = probe(belief)
    if parts.latent_blocks is not None:  # the paper's latent groups: one row per block
        for block in range(int(parts.latent_blocks.max()) + 1):
            rows[f"block {block}"] = probe(full[:, parts.latent_blocks == block])
    out["r2_rows"] = rows
    out.update(statistic_probes(getattr(info, "reward_statistic", None), names, factors, actor=actor, full=full,
                                groups=episode, seed=seed, steps=probe_steps))
    return out


def statistic_probes(terms, names, factors: torch.Tensor, *, actor: torch.Tensor, full: torch.Tensor,
                     groups: torch.Tensor, seed: int = 0, steps: int = 1500) -> dict:
    """``statistic_r2`` (from ``actor``, the features the actor reads) and ``statistic_r2_full`` (from ``full``): the
    reward statistic's ``terms`` (:func:`~mist_torchrl.envs.spec.reward_statistic`) computed from ``factors``
    (columns ``names``), each coordinate scored by :func:`~mist_torchrl.evaluation.probes.probe_r2` split by
    ``groups`` (episodes), ``steps`` optimisation steps. ``terms`` ``None`` (unknown): both ``None`` and ``statistic_note`` says why."""
    if terms is None:
        return {"statistic_r2": None, "statistic_r2_full": None, "statistic_note": STATISTIC_NOTE}
    statistic, stat_names = statistic_values(terms, names, factors), list(statistic_names(terms))

    def probe(features):
        return probe_r2(features, statistic, names=stat_names, seed=seed, groups=groups, steps=steps)

    return {"statistic_r2": probe(actor), "statistic_r2_full": probe(full), "statistic_note": None}


def statistic_table(actor: dict | None, full: dict | None) -> str:
    """The reward statistic's R^2 from what the actor reads and from the full latent, one line per coordinate
    (``""`` when unknown)."""
    if not actor:
        return ""
    width = max(12, *(len(n) for n in actor))
    lines = ["  reward statistic R^2 (what the task needs; actor: what the actor and value read):",
             f"    {'statistic':<{width}} {'actor':>7} {'full':>7}"]
    for name, r2 in actor.items():
        lines.append(f"    {name:<{width}} {r2:7.3f} {(full or {}).get(name, math.nan):7.3f}")
    return "\n".join(lines) + "\n"


def plot_curve(path: Path, history: dict, references: dict, *, label: str = "DreamerV3 policy") -> None:
    """Eval return against env steps (``history["frames"]`` / ``["eval_return"]``), references as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(history["frames"], history["eval_return"], marker="o", label=label)
    for name, value in references.items():
        if value is not None:
            ax.axhline(value, linestyle="--", color="grey" if name == "random" else "green", label=name)
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: Fewer probe episodes than this on the fitting side of the split, and the table says its R^2 cannot be trusted.
FEW_FIT_EPISODES = 10


def r2_table(full, masked, mist, kept, f1, active_dims, latent_dims, *, episodes: int | None = None) -> str:
    """``mist`` is the true MIST set, or ``None`` where it is unknown (simulator suites). A ``nan`` R^2 (the probe's
    answer for a factor constant on the held-out steps, such as a Meta-World object that never moved) prints as
    ``const``, explained under the table. ``episodes``: how many probe episodes the R^2 came from (the probe fits
    on 40 % of them, :func:`~mist_torchrl.evaluation.probes.probe_r2`); with fewer than :data:`FEW_FIT_EPISODES` to fit on,
    a line under the table says that R^2 far below 0 is the probe failing to fit, not the latent missing a
    factor."""
    if not full:
        return ""
    width = max(12, *(len(n) for n in full))
    split = "held-out 60%" if episodes is None else f"held out: 60% of {episodes} episodes"
    lines = [f"  probe R^2 by factor ({split}):", f"    {'factor':<{width}} {'full':>7} {'masked':>7}  in MIST  kept"]

    def cell(r2: float) -> str:
        return f"{'const':>7}" if math.isnan(r2) else f"{r2:7.3f}"

    for name, r2 in full.items():
        m = cell(masked[name]) if masked else "      -"
        k = ("yes" if name in kept else "no") if kept is not None else "-"
        in_mist = "-" if mist is None else ("yes" if name in mist else "no")
        lines.append(f"    {name:<{width}} {cell(r2)} {m}  {in_mist:<7}  {k}")
    if any(math.isnan(r2) for r2 in [*full.values(), *(masked or {}).values()]):
        lines.append("  const: the factor did not change on the held-out steps, so there is nothing to predict")
    fit_episodes = None if episodes is None else round(0.4 * episodes)  # probe_r2's train_fraction
    if fit_episodes is not None and fit_episodes < FEW_FIT_EPISODES:
        lines.append(f"  the probe had {fit_episodes} episodes to fit on: R^2 far below 0 means it could not "
                     f"fit, not that the latent lacks the factor (more: eval.probe_episodes)")
    if f1 is not None:
        lines.append(f"  mask F1 {f1:.2f}, open gates {active_dims}/{latent_dims}")
    elif active_dims is not None:
        lines.append(f"  open gates {active_dims}/{latent_dims} (mask F1 needs the true MIST set)")
    return "\n".join(lines) + "\n"


def plot_r2_matrix(path: Path, rows: dict, mist_factors) -> None:
    """Heat map of ``rows`` (latent group -> factor -> R^2); MIST factors starred. A ``nan`` R^2 (a factor constant
    on the held-out steps) is a grey cell marked ``const``, as in :func:`r2_table`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(next(iter(rows.values())))
    values = [[max(rows[r][n], 0.0) if not math.isnan(rows[r][n]) else math.nan for n in names] for r in rows]
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.85")
    fig, ax = plt.subplots(figsize=(1.1 * len(names) + 2.5, 0.6 * len(rows) + 1.5))
    image = ax.imshow(values, vmin=0, vmax=1, cmap=cmap, aspect="auto")
    ax.set_xticks(range(len(names)), [n + ("*" if n in mist_factors else "") for n in names], rotation=30)
    ax.set_yticks(range(len(rows)), list(rows))
    for i, row in enumerate(values):
        for j, v in enumerate(row):
            text, color = ("const", "black") if math.isnan(v) else (f"{v:.2f}", "white" if v < 0.6 else "black")
            ax.text(j, i, text, ha="center", va="center", color=color, fontsize=8)
    ax.set_title("probe R^2: latent group -> true factor (* = MIST)")
    fig.colorbar(image, ax=ax, fraction=0.03)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_active_fraction(path: Path, history: dict) -> None:
    """Open-gate fraction against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(history["gate_frames"], history["active_fraction"])
    ax.set_xlabel("env steps")
    ax.set_ylabel("open-gate fraction")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
