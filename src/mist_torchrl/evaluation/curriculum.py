"""Curricula compared: the paper's min-max target (the largest world-model error over the tasks of the set) and the
final returns of task-sequence runs that differ in ``sequence.curriculum``.

Each run's result (``mist_dreamer.py sequence.tasks=[...] sequence.curriculum=... eval.out=...``) holds
``world_model_error``: after each task, every task's world-model loss on one fixed random-policy batch of its env
(the same batch in every run of that seed, whatever the order), and its ``max`` over the tasks. From the command
line: ``python -m mist_torchrl.evaluation.curriculum RUN.json [RUN.json ...] [--plot curves.png]``.
"""

from __future__ import annotations

import os
import statistics
from pathlib import Path

from mist_torchrl.evaluation.results import read_sequence_result

__all__ = ["TASK_TERMS", "curriculum_row", "curriculum_summary", "error_parts", "plot_curricula"]

PLOT_SUFFIXES = (".png", ".pdf", ".svg")

# The world-model loss terms that depend on the task's reward (the rest, reconstruction and the KL terms, model the
# observations and the dynamics, which the tasks of a set share).
TASK_TERMS = ("loss_model_reward", "loss_model_continue")


def error_parts(terms: dict) -> dict:
    """One task's world-model error split in two: ``reward`` (the :data:`TASK_TERMS`) and ``observation`` (the
    other terms: reconstruction and KL). A reward head that does not know the task cannot fit two tasks' rewards on
    the same observations, so the reward part measures that, and the observation part what the set can share."""
    reward = sum(v for k, v in terms.items() if k in TASK_TERMS)
    observation = sum(v for k, v in terms.items() if k != "total" and k not in TASK_TERMS)
    return {"observation": observation, "reward": reward}


def curriculum_row(result: dict) -> dict:
    """One run: its curriculum, seed, training order, the max error after each task (``frames``, ``max``,
    ``argmax``), the final max, the final max of each part (:func:`error_parts`: ``final_max_by_part``, with the
    task at the max), each task's normalized return and their mean."""
    errors = result.get("world_model_error") or []
    if not errors:
        raise ValueError("the result has no world_model_error: run the sequence with sequence.error_steps > 0")
    returns = {t["name"]: t.get("normalized_return") for t in result["tasks"]}
    known = [v for v in returns.values() if v is not None]
    parts = {name: error_parts(terms) for name, terms in errors[-1]["tasks"].items()}
    by_part = {}
    for part in ("observation", "reward"):
        if parts:
            worst = max(parts, key=lambda name: parts[name][part])
            by_part[part] = {"max": parts[worst][part], "argmax": worst}
    return {"curriculum": result["curriculum"]["mode"], "seed": result.get("seed"),
            "order": [t["name"] for t in result["tasks"]],
            "max_error": [{"frames": e["frames"], "max": e["max"], "argmax": e["argmax"]} for e in errors],
            "final_max_error": errors[-1]["max"], "final_max_by_part": by_part, "normalized_return": returns,
            "mean_normalized_return": statistics.fmean(known) if known else None}


def curriculum_summary(results: list[dict]) -> dict:
    """``runs`` (:func:`curriculum_row` of each) and ``by_curriculum``: per curriculum the runs' final max errors (of
    the whole loss and of each part, :func:`error_parts`) and mean normalized returns, with their means (seeds
    paired by the caller's choice of runs)."""
    rows = [curriculum_row(r) for r in results]
    by = {}
    for row in rows:
        entry = by.setdefault(row["curriculum"], {"seeds": [], "final_max_error": [], "final_max_observation": [],
                                                  "final_max_reward": [], "mean_normalized_return": []})
        entry["seeds"].append(row["seed"])
        entry["final_max_error"].append(row["final_max_error"])
        for part in ("observation", "reward"):
            if part in row["final_max_by_part"]:
                entry[f"final_max_{part}"].append(row["final_max_by_part"][part]["max"])
        entry["mean_normalized_return"].append(row["mean_normalized_return"])
    for entry in by.values():
        entry["mean_final_max_error"] = statistics.fmean(entry["final_max_error"])
        for part in ("observation", "reward"):
            values = entry[f"final_max_{part}"]
            entry[f"mean_final_max_{part}"] = statistics.fmean(values) if values else None
        returns = [v for v in entry["mean_normalized_return"] if v is not None]
        entry["mean_of_mean_normalized_return"] = statistics.fmean(returns) if returns else None
    return {"runs": rows, "by_curriculum": by}


def plot_curricula(path: Path, results: list[dict]) -> None:
    """The max world-model error over the set after each task, one line per run, coloured by curriculum."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [curriculum_row(r) for r in results]
    modes = sorted({row["curriculum"] for row in rows})
    fig, ax = plt.subplots(figsize=(6, 4))
    for row in rows:
        c = f"C{modes.index(row['curriculum'])}"
        ax.plot([e["frames"] for e in row["max_error"]], [e["max"] for e in row["max_error"]], marker="o", color=c,
                alpha=0.8, label=f"{row['curriculum']}, seed {row['seed']}")
    ax.set_xlabel("env steps of the sequence (after each task)")
    ax.set_ylabel("max over tasks of the world-model loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """``python -m mist_torchrl.evaluation.curriculum RUN.json ... [--plot P]``: :func:`curriculum_summary` as
    JSON (and :func:`plot_curricula` to ``P``)."""
    import argparse
    import json

    parser = argparse.ArgumentParser(description="task-sequence runs compared by curriculum (min-max world-model "
                                                 "error, final returns)")
    parser.add_argument("runs", nargs="+", help="result JSONs of sequence runs (sequence.error_steps > 0)")
    parser.add_argument("--plot", help="write the max-error curves to this image (.png, .pdf, .svg)")
    args = parser.parse_args(argv)
    if args.plot:  # before any output: a bad image path fails on its own
        plot = Path(args.plot)
        if plot.is_dir() or plot.suffix.lower() not in PLOT_SUFFIXES:
            parser.error(f"--plot {args.plot}: give an image file ending in {', '.join(PLOT_SUFFIXES)}")
        if not plot.parent.is_dir() or not os.access(plot.parent, os.W_OK):
            parser.error(f"--plot {args.plot}: its folder {str(plot.parent)!r} does not exist or is not writable")
    results = []
    for path in args.runs:
        try:
            results.append(read_sequence_result(path))
        except ValueError as err:
            parser.error(str(err))
        if not results[-1].get("world_model_error"):
            parser.error(f"{path} has no world_model_error: a sequence run (sequence.tasks=[...]) with "
                         "sequence.error_steps > 0")
        if not isinstance((results[-1].get("curriculum") or {}).get("mode"), str):
            parser.error(f"{path} has no curriculum.mode: not the result of mist_dreamer.py sequence.tasks=[...]")
    print(json.dumps(curriculum_summary(results), indent=1))
    if args.plot:
        plot_curricula(Path(args.plot), results)


if __name__ == "__main__":
    main()
