"""The result of a run, one way for every recipe: the JSON file (``eval.out``) and the summary printed at the end."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["format_summary", "normalized_return", "read_sequence_result", "write_json"]


def write_json(path: str | Path, payload: dict) -> None:
    """Write ``payload`` as indented JSON, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n")


def read_sequence_result(path: str | Path) -> dict:
    """A task sequence's result JSON (``mist_dreamer.py sequence.tasks=[...] eval.out=...``), checked for what the
    sequence tools read: ``tasks``, a list of task results, each with its ``name`` and ``eval_curve`` (``frames`` and
    ``eval_return``, at least one evaluation). Raises ``ValueError`` with one line naming the file and what is
    wrong."""
    path = Path(path)
    try:
        result = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{str(path)!r} cannot be read: {err.strerror if isinstance(err, OSError) else err}") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{str(path)!r} is not JSON: {err}") from None
    tasks = result.get("tasks") if isinstance(result, dict) else None
    if not isinstance(tasks, list):  # a malformed file, reported like the others: ValueError, not TypeError
        raise ValueError(f"{str(path)!r} is not a sequence result (no 'tasks' list): "  # noqa: TRY004
                         "run mist_dreamer.py with sequence.tasks=[...] eval.out=...")
    for i, task in enumerate(tasks):
        curve = task.get("eval_curve") if isinstance(task, dict) else None
        if not isinstance(task, dict) or "name" not in task or not isinstance(curve, dict) or not curve.get(
                "frames") or len(curve.get("eval_return") or []) != len(curve["frames"]):
            raise ValueError(f"{str(path)!r}: tasks[{i}] is not a task result with a 'name' and an 'eval_curve' "
                             "(frames and eval_return, at least one evaluation)")
    return result


def normalized_return(eval_return: float, random_return: float, oracle_return: float | None) -> float | None:
    """``(eval - random) / (oracle - random)``: 0 is the random policy, 1 the oracle; ``None`` without an oracle
    (or when the two references coincide)."""
    if oracle_return is None or oracle_return == random_return:
        return None
    return (eval_return - random_return) / (oracle_return - random_return)


def _fmt(value) -> str:
    return f"{value:9.2f}" if value is not None else "      n/a"


def format_summary(title: str, result: dict, *, extra: str = "") -> str:
    """The end-of-run summary: ``title``, then the returns (eval, random, oracle, normalized), the success rate
    when the suite has one, and ``extra`` lines; ``result`` holds the keys of the result JSON."""
    oracle = result.get("oracle_return")
    note = result.get("oracle_note")
    lines = [
        f"\n{title}",
        f"  eval return    {_fmt(result['eval_return'])}",
        f"  random policy  {_fmt(result['random_return'])}",
        f"  oracle policy  {_fmt(oracle)}" + ("" if oracle is not None or not note else f"   ({note})"),
        f"  normalized     {_fmt(result.get('normalized_return'))}   (0 = random, 1 = oracle)",
    ]
    if result.get("success_rate") is not None:
        lines.append(f"  success rate   {_fmt(result['success_rate'])}   "
                     f"(random {_fmt(result.get('random_success_rate')).strip()})")
    return "\n".join(lines) + "\n" + extra
