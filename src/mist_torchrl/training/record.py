"""What a run counts and records as it goes (frames, updates, trajectory ids, evaluations, loss traces), in plain
dicts that a checkpoint stores and a resumed run continues."""

from __future__ import annotations

import time

from tensordict import TensorDictBase

from mist_torchrl import keys

__all__ = ["TRACED", "RunRecord"]

#: The prefixes of the learner metrics a run traces: every loss term, and a parted latent's per-part KL and dual
#: variable (``latent="denoised"`` / ``"repo"``; the stock latent writes neither).
TRACED = ("loss_", "kl_", "repo_")


class RunRecord:
    """The counters and history of one run.

    ``counters``: ``frames``, ``updates``, ``wall_time_s``, ``sim_errors`` and the trajectory numbering
    (``traj_offset``, ``traj_next``). ``history``: the evaluation curve (``frames``, ``eval_return``, success rates),
    the references (``random_return``, ``oracle_return``), the loss trace and the open-gate fraction per collector
    batch. Both are plain dicts (checkpointed as they are); pass a checkpoint's to resume.
    """

    def __init__(self, counters: dict | None = None, history: dict | None = None):
        self.counters = counters if counters is not None else {"frames": 0, "updates": 0, "wall_time_s": 0.0,
                                                               "sim_errors": 0}
        self.history = history if history is not None else {"frames": [], "eval_return": []}
        self._segment = time.perf_counter()

    def wall_time(self) -> float:
        """Seconds run so far, resumed segments included; folds the current segment into ``wall_time_s``."""
        now = time.perf_counter()
        self.counters["wall_time_s"] += now - self._segment
        self._segment = now
        return self.counters["wall_time_s"]

    def elapsed(self) -> float:
        """Seconds run so far, resumed segments included (reads the clock, changes nothing)."""
        return self.counters["wall_time_s"] + time.perf_counter() - self._segment

    def fresh_episodes(self) -> None:
        """Number the next trajectories after every stored one (a collector resumed on fresh episodes counts from 0)."""
        self.counters["traj_offset"] = self.counters.get("traj_next", 0)

    def renumber(self, data: TensorDictBase) -> TensorDictBase:
        """Shift ``data``'s trajectory ids past every stored one (so the sampler never joins a new episode to an old
        one) and count its frames and simulator errors."""
        traj = data.get(keys.TRAJ_KEY) + self.counters.setdefault("traj_offset", 0)
        data.set(keys.TRAJ_KEY, traj)
        self.counters["traj_next"] = max(self.counters.get("traj_next", 0), int(traj.max()) + 1)
        self.counters["frames"] += data.numel()
        if ("next", keys.SIM_ERROR) in data.keys(True):
            self.counters["sim_errors"] = self.counters.get("sim_errors", 0) + int(data["next", keys.SIM_ERROR].sum())
        return data

    def record_eval(self, result: dict) -> None:
        """One evaluation (:func:`~mist_torchrl.evaluation.evaluate_episodes`) at the current frame count."""
        h = self.history
        h["frames"].append(self.counters["frames"])
        h["eval_return"].append(result["return"])
        if result["success_rate"] is not None:
            h.setdefault("eval_success_rate", []).append(result["success_rate"])
            h["eval_subtask_success"] = result["subtask_success"]

    def record_metrics(self, metrics) -> None:
        """A collector batch's mean learner metrics: the open-gate fraction and every scalar ``loss_*`` term, with a
        parted latent's ``kl_<part>`` and ``repo_*`` (the dual variable) entries (:data:`TRACED`)."""
        h, frames = self.history, self.counters["frames"]
        if "mist_active_fraction" in metrics.keys():
            h.setdefault("gate_frames", []).append(frames)
            h.setdefault("active_fraction", []).append(metrics["mist_active_fraction"].item())
        trace = h.setdefault("loss_trace", {"frames": []})
        trace["frames"].append(frames)
        for key, value in metrics.items():
            if isinstance(key, str) and key.startswith(TRACED) and value.numel() == 1:
                trace.setdefault(key, []).append(value.item())

    def state_dict(self) -> dict:
        return {"counters": dict(self.counters), "history": self.history}
