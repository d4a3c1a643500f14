"""Task sequences of factored specs: the shipped ones (:data:`SEQUENCES`) and :func:`sequence_specs`, which turns
a list of specs into tasks one agent can train on in turn (``draws: per_name``, one seed, a shared interface)."""

from __future__ import annotations

import dataclasses

from mist_torchrl.envs.spec import FactoredSpec, SpecError, load_spec

__all__ = ["SEQUENCES", "sequence_specs"]


#: The shipped task sequences, for a recipe to name one: sequence name -> its tasks' built-in spec names, in
#: training order (load them with :func:`sequence_specs`). ``pair``: one factor set, the reward moves from reaching
#: a goal (MIST set: agent, goal) to heating through the lamp (lamp, heat). ``object``: reach the goal (agent,
#: goal); then a box appears and the agent pushes it to the goal (agent, goal, box); then the lamp, a distractor
#: so far, joins the box in a target reward (agent, lamp, box). ``move``: the agent reaches the goal (agent,
#: goal); then the hand, a distractor so far, reaches it (hand, goal); then the hand reaches a beacon that appears
#: only in the last task (hand, beacon). Each spec's header comment states its true MIST set.
SEQUENCES: dict[str, tuple[str, ...]] = {
    "pair": ("pair_reach", "pair_lamp"),
    "object": ("seq_object_1", "seq_object_2", "seq_object_3"),
    "move": ("seq_move_1", "seq_move_2", "seq_move_3"),
}

_SHARED_FACTOR_FIELDS = ("static", "init", "noise_std", "step", "observed", "reveal")


def _task(i: int, spec: FactoredSpec) -> str:
    return f"task[{i}] {spec.name!r}"


def _check_one_agent(specs: list[FactoredSpec]) -> None:
    """Every task has the first task's observation kind and size, action dim and episode length."""
    def interface(s: FactoredSpec) -> dict:
        size = {"obs.dim": s.obs_dim} if s.obs_kind == "vector" else {"obs.size": s.pixel_size}
        return {"obs.kind": s.obs_kind, **size, "action_dim": s.action_dim, "episode_length": s.episode_length}

    first = interface(specs[0])
    for i, s in enumerate(specs[1:], start=1):
        for key, value in interface(s).items():
            if first.get(key) != value:
                raise SpecError(f"{_task(i, s)} has {key} {value} but {_task(0, specs[0])} has {first.get(key)}; "
                                "every task of a sequence must fit one agent")


def _check_shared_factors(specs: list[FactoredSpec]) -> None:
    """A factor in two tasks has the same options, and the same parents among the factors both tasks have."""
    for i, a in enumerate(specs):
        for j in range(i + 1, len(specs)):
            b = specs[j]
            common = set(a.factor_names) & set(b.factor_names)
            for name in (n for n in a.factor_names if n in common):
                fa, fb = a.factors[a.index(name)], b.factors[b.index(name)]
                for key in _SHARED_FACTOR_FIELDS:
                    if getattr(fa, key) != getattr(fb, key):
                        raise SpecError(f"factor {name!r} has {key} {getattr(fa, key)} in {_task(i, a)} but "
                                        f"{getattr(fb, key)} in {_task(j, b)}; a factor shared by two tasks must "
                                        f"keep {', '.join(_SHARED_FACTOR_FIELDS)}")
                pa = sorted(p for p in fa.factor_parents if p in common)
                pb = sorted(p for p in fb.factor_parents if p in common)
                if pa != pb or sorted(fa.action_parents) != sorted(fb.action_parents):
                    raise SpecError(
                        f"factor {name!r} has parents {pa + [f'action:{x}' for x in sorted(fa.action_parents)]} in "
                        f"{_task(i, a)} but {pb + [f'action:{x}' for x in sorted(fb.action_parents)]} in "
                        f"{_task(j, b)} (parents both tasks have); a shared factor may differ only by parents "
                        "that one of the two tasks lacks")


def sequence_specs(specs: str | list | tuple) -> list[FactoredSpec]:
    """The tasks of a task sequence, as specs that one agent can train on in turn.

    Args:
        specs: a name in :data:`SEQUENCES`, or a list of specs (built-in names, YAML paths, dicts or
            :class:`FactoredSpec`), in training order.

    Returns:
        Copies with ``draws="per_name"`` and the first spec's ``seed``: a factor with the same name then has the
        same transition weights from the parents both tasks have, the same drawn reward target and the same row of
        the observation map (pixels: the same track and colour) in every task, so an encoder that learned it in
        one task still reads it in the next.

    Raises:
        SpecError: an unknown sequence name; a task whose ``obs.kind``, ``obs.dim`` (pixels: ``obs.size``),
            ``action_dim`` or ``episode_length`` differs from the first task's (naming the task and both values);
            a factor in two tasks with a different ``static``, ``init``, ``noise_std``, ``step``, ``observed`` or
            ``reveal``, or with different parents among the factors both tasks have (naming factor and tasks).

    Examples:
        >>> [s.name for s in sequence_specs("object")]
        ['seq_object_1', 'seq_object_2', 'seq_object_3']
        >>> sequence_specs(["pair_reach", "pair_lamp"])[1].draws
        'per_name'
    """
    if isinstance(specs, str):
        if specs not in SEQUENCES:
            raise SpecError(f"unknown task sequence {specs!r}; shipped sequences: {', '.join(SEQUENCES)} "
                            "(or pass a list of specs)")
        specs = SEQUENCES[specs]
    if not isinstance(specs, (list, tuple)) or not specs:
        raise SpecError(f"a task sequence must be a non-empty list of specs or a name in SEQUENCES, got {specs!r}")
    loaded = [load_spec(s) for s in specs]
    out = [dataclasses.replace(s, draws="per_name", seed=loaded[0].seed) for s in loaded]
    _check_one_agent(out)
    _check_shared_factors(out)
    return out
