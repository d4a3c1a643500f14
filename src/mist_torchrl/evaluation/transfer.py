"""Task sequences: what the prior buys (transfer against from-scratch runs) and the sequence's plot.

A sequence's result (``mist_dreamer.py sequence.tasks=[...] eval.out=...``) holds ``tasks``: each task's result in
training order, with its ``eval_curve`` (``frames``, ``eval_return``) counted from that task's start.
:func:`transfer_summary` reads two such results, one with ``sequence.prior=true`` and one with ``false``; from the
command line: ``python -m mist_torchrl.evaluation.transfer prior.json scratch.json``.
"""

from __future__ import annotations

import math
from pathlib import Path

from mist_torchrl.evaluation.results import normalized_return, read_sequence_result

__all__ = ["plot_sequence", "steps_to_reach", "transfer_summary"]


def steps_to_reach(curve: dict, level: float) -> int | None:
    """The first evaluated env step at which ``curve["eval_return"]`` is at least ``level`` (``None``: never)."""
    for frames, value in zip(curve["frames"], curve["eval_return"]):
        if value >= level:
            return int(frames)
    return None


def _at(curve: dict, frames: int) -> float:
    """The curve's eval return at the last evaluation at or before ``frames``."""
    best = None
    for f, value in zip(curve["frames"], curve["eval_return"]):
        if f <= frames:
            best = value
    return curve["eval_return"][0] if best is None else best


def transfer_summary(prior: dict, scratch: dict) -> list[dict]:
    """Per task of ``prior`` after its first (matched to ``scratch``'s task of the same ``name``): ``steps_ratio``
    (the env steps the prior run needed to reach the from-scratch run's final eval return, over the from-scratch
    run's steps; ``None`` when it never did), and ``normalized_gap`` (the prior run's normalized return minus the
    from-scratch run's at the same env steps, the from-scratch run's last evaluation; ``None`` without an oracle).

    Raises ``ValueError`` naming a task ``scratch`` lacks.
    """
    by_name = {t["name"]: t for t in scratch["tasks"]}
    rows = []
    for task in prior["tasks"][1:]:
        if task["name"] not in by_name:
            raise ValueError(f"task {task['name']!r} is not in the from-scratch result (it has "
                             f"{', '.join(by_name)})")
        base = by_name[task["name"]]
        final, steps = base["eval_curve"]["eval_return"][-1], base["eval_curve"]["frames"][-1]
        reach = steps_to_reach(task["eval_curve"], final)
        at_equal = _at(task["eval_curve"], steps)
        gap = None
        if base.get("oracle_return") is not None:
            gap = (normalized_return(at_equal, task["random_return"], task["oracle_return"])
                   - normalized_return(final, base["random_return"], base["oracle_return"]))
        rows.append({"name": task["name"], "scratch_final": final, "prior_at_equal_steps": at_equal,
                     "steps_to_reach": reach, "scratch_steps": steps,
                     "steps_ratio": None if reach is None else reach / max(steps, 1), "normalized_gap": gap})
    return rows


def plot_sequence(path: Path, result: dict) -> None:
    """Each task's eval curve (env steps from the task's start), and the curriculum's scores at each pick (where the
    curriculum scored: ``sequence.curriculum=disagreement``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = [p for p in result["curriculum"]["picks"] if p.get("scores")]
    errors = result.get("world_model_error") or []
    panels = 1 + bool(errors) + bool(picks)
    fig, axes = plt.subplots(1, panels, figsize=(5.5 * panels, 4), squeeze=False)
    ax = axes[0][0]
    for i, task in enumerate(result["tasks"]):
        curve = task["eval_curve"]
        ax.plot(curve["frames"], curve["eval_return"], marker="o", label=f"{i}: {task['name']}")
    ax.set_xlabel("env steps in the task")
    ax.set_ylabel("eval return")
    ax.set_title("prior" if result["sequence"]["prior"] else "from scratch")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if errors:
        ax = axes[0][1]
        frames = [e["frames"] for e in errors]
        for c, name in enumerate(errors[0]["tasks"]):
            ax.plot(frames, [e["tasks"][name]["total"] for e in errors], marker="o", color=f"C{c}", label=name)
        ax.plot(frames, [e["max"] for e in errors], color="black", lw=2.5, ls="--", label="max over tasks")
        ax.set_xlabel("env steps of the sequence (after each task)")
        ax.set_ylabel("world-model loss on the task's random-policy batch")
        ax.set_title(f"world-model error ({result['curriculum'].get('mode', '?')} order)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if picks:
        ax = axes[0][-1]
        width = 0.8 / max(len(p["candidates"]) for p in picks)
        centres, labels = [], []
        for p in picks:
            n = len(p["candidates"])
            for c, (name, score) in enumerate(zip(p["candidates"], p["scores"])):
                prob = p["probs"][c] if p.get("probs") else math.nan
                x = p["stage"] + (c - (n - 1) / 2) * width
                chosen = name == p["chosen"]
                ax.bar(x, score, width * 0.95, color=f"C{c}", edgecolor="black" if chosen else "none",
                       hatch="//" if chosen else None)
                ax.text(x, score, f"{name}\np={prob:.2f}", ha="center", va="bottom", fontsize=7)
            centres.append(p["stage"])
            # "random": a domain-randomisation (or empty-buffer) pick, uniform whatever the scores
            labels.append(f"pick {p['stage']}\n{p['chosen']} ({'uniform' if p['how'] == 'random' else p['how']})")
        ax.set_xticks(centres, labels, fontsize=8)
        ax.set_xlabel("pick (tasks trained before it; hatched: the task entered)")
        ax.set_ylabel("Eq. 6 score (disagreement + reward loss)")
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """``python -m mist_torchrl.evaluation.transfer PRIOR.json SCRATCH.json``: :func:`transfer_summary` as JSON."""
    import argparse
    import json

    parser = argparse.ArgumentParser(description="transfer of a task sequence's prior against from-scratch runs")
    parser.add_argument("prior", help="result JSON of a sequence run with sequence.prior=true")
    parser.add_argument("scratch", help="result JSON with sequence.prior=false (or any run holding the same tasks)")
    args = parser.parse_args(argv)
    if Path(args.prior).resolve() == Path(args.scratch).resolve():
        parser.error(f"prior and scratch are the same file ({args.prior}): give the sequence.prior=true run and "
                     "the sequence.prior=false run")
    try:
        prior, scratch = read_sequence_result(args.prior), read_sequence_result(args.scratch)
    except ValueError as err:
        parser.error(str(err))
    if (prior.get("sequence") or {}).get("prior") is False:
        parser.error(f"{args.prior} was run with sequence.prior=false: the first argument is the prior run "
                     "(sequence.prior=true), the second the from-scratch one")
    if len(prior["tasks"]) < 2:
        parser.error(f"{args.prior} holds {len(prior['tasks'])} task(s): transfer is measured on the tasks after the "
                     "first, so the prior run needs at least 2")
    try:
        rows = transfer_summary(prior, scratch)
    except ValueError as err:
        parser.error(f"{args.prior} against {args.scratch}: {err}")
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
