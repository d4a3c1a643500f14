"""Evaluation: episodes of a policy next to random and oracle references, linear probes of the latent (R^2 per
factor), the structure report, the tables and plots, and the result JSON every recipe writes."""

from mist_torchrl.evaluation.episodes import OraclePolicy, average_return, evaluate_episodes
from mist_torchrl.evaluation.probes import collect_latents, f1_score, kept_factors, probe_r2
from mist_torchrl.evaluation.report import plot_active_fraction, plot_curve, plot_r2_matrix, r2_table, structure_report
from mist_torchrl.evaluation.results import format_summary, normalized_return, write_json

__all__ = ["OraclePolicy", "average_return", "collect_latents", "evaluate_episodes", "f1_score", "format_summary",
           "kept_factors", "normalized_return", "plot_active_fraction", "plot_curve", "plot_r2_matrix",
           "plot_sequence", "probe_r2", "r2_table", "steps_to_reach", "structure_report", "transfer_summary",
           "write_json"]

# The task-sequence helpers load on first use: ``python -m mist_torchrl.evaluation.transfer`` (or ``.curriculum``)
# then runs its module once, not after this package has imported it (runpy warns about that).
_LAZY = {"plot_sequence": "transfer", "steps_to_reach": "transfer", "transfer_summary": "transfer"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"mist_torchrl.evaluation.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
