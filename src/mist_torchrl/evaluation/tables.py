"""Tables, curves and a CSV from many runs' result JSONs (what ``recipes/paper_tables.py`` writes).

Cells are ``mean ± s.e.`` over seeds (the standard error of the mean, ``std / sqrt(n)`` with the
sample standard deviation; ``n = 1`` shows the value alone), the layout of the paper's tables:
one row per task, one column per method.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path


def mean_se(values: Iterable[float | None]) -> tuple[float | None, float | None, int]:
    """``(mean, standard error, n)`` of the values that are not ``None`` (``(None, None, 0)`` if none are)."""
    xs = [float(v) for v in values if v is not None]
    if not xs:
        return None, None, 0
    mean = sum(xs) / len(xs)
    if len(xs) == 1:
        return mean, None, 1
    var = sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)
    return mean, math.sqrt(var / len(xs)), len(xs)


def format_cell(values: Sequence[float | None], digits: int = 1) -> str:
    """``"m ± se"`` over the values (``"m"`` for one value, ``"-"`` for none)."""
    mean, se, n = mean_se(values)
    if n == 0:
        return "-"
    if se is None:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {se:.{digits}f}"


def markdown_table(cells: dict[tuple[str, str], Sequence[float | None]], *, rows: Sequence[str],
                   columns: Sequence[str], corner: str, row_labels: dict | None = None,
                   column_labels: dict | None = None, digits: int = 1) -> str:
    """A markdown table of :func:`format_cell` over ``cells[(row, column)]`` (missing cells show ``-``)."""
    row_labels, column_labels = row_labels or {}, column_labels or {}
    lines = ["| " + " | ".join([corner, *(column_labels.get(c, c) for c in columns)]) + " |",
             "| " + " | ".join(["---"] * (len(columns) + 1)) + " |"]
    for r in rows:
        line = [row_labels.get(r, r), *(format_cell(cells.get((r, c), ()), digits) for c in columns)]
        lines.append("| " + " | ".join(line) + " |")
    return "\n".join(lines)


def mean_curve(curves: Sequence[dict], key: str = "eval_return") -> tuple[list, list, list]:
    """Mean and standard error over seeds at the env steps every curve has (``curves``: the
    ``eval_curve`` dicts of the result JSONs, ``{"frames": [...], key: [...]}``).

    Returns ``(frames, means, standard errors)``; the errors are 0 for a single curve.
    """
    if not curves:
        return [], [], []
    points = [{f: v for f, v in zip(c["frames"], c[key]) if v is not None} for c in curves]
    common = sorted(set.intersection(*(set(p) for p in points)))
    means, errors = [], []
    for f in common:
        mean, se, _ = mean_se(p[f] for p in points)
        means.append(mean)
        errors.append(se or 0.0)
    return common, means, errors


def plot_learning_curves(path: Path, curves: dict[str, Sequence[dict]], *, title: str,
                         references: dict | None = None, key: str = "eval_return",
                         ylabel: str = "eval return") -> None:
    """One line per method (``curves[label]``: its seeds' curves), mean with a shaded standard error band,
    as the paper's figures; ``references`` (e.g. random, oracle) as dashed lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label, seeds in curves.items():
        frames, means, errors = mean_curve(seeds, key)
        if not frames:
            continue
        line, = ax.plot(frames, means, marker="o", markersize=3, label=f"{label} (n={len(seeds)})")
        ax.fill_between(frames, [m - e for m, e in zip(means, errors)], [m + e for m, e in zip(means, errors)],
                        color=line.get_color(), alpha=0.2)
    for name, value in (references or {}).items():
        if value is not None:
            ax.axhline(value, linestyle="--", color="grey", linewidth=1)
            ax.annotate(name, (0, value), xycoords=("axes fraction", "data"), fontsize=8, color="grey",
                        va="bottom")
    ax.set_title(title)
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_csv(path: Path, records: Sequence[dict], fields: Sequence[str]) -> None:
    """One row per record, the given ``fields`` as columns (missing ones empty)."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
        writer.writeheader()
        for record in records:
            writer.writerow({k: ("" if record.get(k) is None else record.get(k)) for k in fields})


PAPER_AVERAGE = ("C-pos", "C-orient", "G-pos", "G-orient", "G-openness", "C-mass")
"""The columns the paper's RoboSuite probing average is taken over (every column but the size)."""


def probe_groups(r2: dict[str, float]) -> dict[str, float]:
    """The RoboSuite probing scene's per-factor R^2 in the paper's columns (mean over each column's factors, as
    :data:`~mist_torchrl.envs.robosuite.PROBE_GROUPS`, over the factors with an R^2: ``nan`` marks one constant on
    the held-out episodes, such as every size here), then ``average`` over :data:`PAPER_AVERAGE`; the scene's own
    ``C-friction`` column is reported but not averaged (the paper has none)."""
    from mist_torchrl.envs.robosuite import probe_group_members

    out = {}
    for column, members in probe_group_members(list(r2)).items():
        defined = [r2[n] for n in members if not math.isnan(r2[n])]
        out[column] = sum(defined) / len(defined) if defined else float("nan")
    averaged = [out[c] for c in PAPER_AVERAGE if not math.isnan(out[c])]
    out["average"] = sum(averaged) / len(averaged) if averaged else float("nan")
    return out


def probing_markdown(results: dict[str, dict[str, float]], names: Sequence[str]) -> str:
    """The probing table: one row per method, one column per factor of ``names`` and the average (R^2)."""
    header = "| method | " + " | ".join(names) + " | average |"
    lines = [header, "|" + "---|" * (len(names) + 2)]
    for method, r2 in results.items():
        lines.append(f"| {method} | " + " | ".join(f"{r2[n]:.2f}" for n in names) + f" | {r2['average']:.2f} |")
    return "\n".join(lines)
