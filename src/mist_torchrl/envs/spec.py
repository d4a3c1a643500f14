"""Specs of the built-in factored POMDP: parsing, validation and the MIST set.

A spec names the hidden state factors, each factor's one-step parents (other
factors and/or action dimensions ``"action:<i>"``), which factors the reward
reads, and how observations are formed. It can be given as a dict, a path to a
YAML file, or the name of a spec shipped with the package (see
:func:`builtin_specs`). Every field is checked at construction and a bad one
raises :class:`SpecError` with one message naming the field::

    action_dim: 2
    obs: {kind: vector, dim: 32}          # kind: vector | pixels (pixels: size, e.g. 64)
    episode_length: 200
    factors:                              # name -> parents + optional fields
      agent_x: {parents: [agent_x, "action:0"]}
      goal_x:  {parents: [goal_x], static: true}
      noise:   {parents: [noise], noise_std: 0.1}
    reward_parents: [agent_x, goal_x]
    reward: {kind: distance, pairs: [[agent_x, goal_x]]}   # or {kind: target}
    reward_statistic: [[agent_x, goal_x]]  # optional; default: the reward's own statistic (below)
    seed: 0
    draws: joint                          # optional: joint (default) | per_name, see below

Optional per-factor fields: ``static`` (constant within an episode, redrawn at
reset), ``noise_std`` (transition noise, default 0.01), ``step`` (largest move
per step for factors that are their own parent, default 0.1), ``init``
(``[low, high]`` range drawn at reset, inside ``[-1, 1]``, default ``[-1, 1]``).

Hidden factors (probing scaffolds): ``observed: false`` leaves a factor out of the
observation (its input to the observation map is 0); ``reveal`` then lets it show
only while every listed condition holds, each a ``[low, high]`` interval on another
factor's current value or on one action dimension of the step (action conditions
never hold at reset)::

    mass_a: {parents: [mass_a], static: true, observed: false,
             reveal: {lift: [0.0, 1.0], agent_x: [0.0, 1.0]}}   # shows while lifted on the right
    wiring: {parents: [wiring], static: true, observed: false,
             reveal: {switch: [0.0, 1.0], "action:2": [0.5, 1.0]}}

A hidden factor without ``reveal`` never shows.

The *reward statistic* is what a sufficient latent must hold for the task, each coordinate separately
(:attr:`FactoredSpec.reward_statistic`): for a ``distance`` reward the difference ``a - b`` of each pair
(named ``"a-b"``), for a ``target`` reward the reward parents themselves (each driven to its target). A
spec may state it as ``reward_statistic``, a list whose entries are a factor name (the factor itself) or
a ``[a, b]`` pair (the difference ``a - b``). Both fields default to today's
behaviour (observed, no gate), so specs without them are unchanged.

*Draws.* The env draws its fixed maps (transition weights, drawn reward targets, the observation map or the
pixel tracks and colours) from ``seed``. With ``draws: joint`` (the default, and what every figure before task
sequences used) one generator walks the whole factor list, so adding a factor changes how every other factor
moves and looks. With ``draws: per_name`` each entry comes from its own generator keyed by the seed and the names
involved (``"{seed}/{child}/{parent}"`` for a weight, ``"{seed}/obs/{name}"`` for a factor's observation row), so
a factor with the same name has the same dynamics and the same contribution to the observation in every spec that
has it. :func:`sequence_specs` turns a list of specs into such a task sequence, checked to fit one agent;
:data:`SEQUENCES` names the shipped ones.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "FactorSpec",
    "FactoredSpec",
    "SpecError",
    "StatisticTerm",
    "builtin_specs",
    "load_spec",
    "mist_set",
    "reward_statistic",
    "spec_dict",
    "statistic_names",
    "statistic_values",
]

#: One coordinate of a reward statistic: ``(a, b)`` is the difference ``a - b`` of two factors, ``(a, None)``
#: the factor ``a`` itself.
StatisticTerm = tuple[str, "str | None"]

_OBS_KINDS = ("vector", "pixels")
_REWARD_KINDS = ("distance", "target")
_DRAWS = ("joint", "per_name")
_TOP_FIELDS = ("action_dim", "obs", "episode_length", "factors", "reward_parents", "reward", "reward_statistic",
               "seed", "name", "draws")
_FACTOR_FIELDS = ("parents", "static", "noise_std", "step", "init", "observed", "reveal")


class SpecError(ValueError):
    """A malformed factored-POMDP spec; the message names the bad field."""


@dataclass(frozen=True)
class FactorSpec:
    """One hidden state factor: its one-step parents and dynamics options."""

    name: str
    factor_parents: tuple[str, ...]
    action_parents: tuple[int, ...]
    static: bool = False
    noise_std: float = 0.01
    step: float = 0.1
    init: tuple[float, float] = (-1.0, 1.0)
    observed: bool = True
    reveal: tuple[tuple[str, float, float], ...] = ()
    """Conditions ``(parent, low, high)`` that must all hold for a hidden factor to show; ``parent`` is a
    factor name or ``"action:<i>"``."""


@dataclass(frozen=True)
class FactoredSpec:
    """A validated factored-POMDP spec. Build it with :func:`load_spec`."""

    name: str
    action_dim: int
    obs_kind: str
    obs_dim: int
    pixel_size: int
    obs_noise_std: float
    episode_length: int
    factors: tuple[FactorSpec, ...]
    reward_parents: tuple[str, ...]
    reward_kind: str
    reward_pairs: tuple[tuple[str, str], ...]
    reward_targets: dict[str, float] = field(default_factory=dict)
    seed: int = 0
    explicit_statistic: tuple[StatisticTerm, ...] | None = None
    """The spec's own ``reward_statistic`` field; ``None``: the reward's default (:attr:`reward_statistic`)."""
    draws: str = "joint"
    """How the env draws its fixed maps from ``seed``: ``"joint"`` (one generator over the whole factor list, so
    adding a factor changes every map) or ``"per_name"`` (each entry from a generator keyed by the seed and the
    names involved, so a factor keeps its dynamics and its look across specs; see :mod:`mist_torchrl.envs.factored`)."""

    @property
    def factor_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.factors)

    @property
    def num_factors(self) -> int:
        return len(self.factors)

    def index(self, name: str) -> int:
        return self.factor_names.index(name)

    def parents_of(self, name: str) -> tuple[str, ...]:
        """Factor parents of ``name`` (actions left out)."""
        return self.factors[self.index(name)].factor_parents

    @property
    def hidden_factors(self) -> tuple[str, ...]:
        """Factors left out of the observation (``observed: false``), in factor order."""
        return tuple(f.name for f in self.factors if not f.observed)

    @property
    def mist_factors(self) -> tuple[str, ...]:
        """True MIST set (Definition 1), in factor order."""
        return mist_set(self)

    @property
    def reward_statistic(self) -> tuple[StatisticTerm, ...]:
        """The reward statistic's terms (:func:`reward_statistic`)."""
        return reward_statistic(self)


def reward_statistic(spec: FactoredSpec) -> tuple[StatisticTerm, ...]:
    """What the task needs a latent to hold, one term per coordinate.

    The spec's ``reward_statistic`` field when it has one; else, for a ``distance`` reward, the pair
    differences ``(a, b)`` (``a - b``) in pair order, and for a ``target`` reward the reward parents
    ``(p, None)`` (each factor itself: the reward is its distance to a fixed target).

    Examples:
        >>> statistic_names(load_spec("default").reward_statistic)
        ('agent_x-goal_x', 'agent_y-goal_y')
        >>> statistic_names(load_spec("dial").reward_statistic)
        ('dial',)
    """
    if spec.explicit_statistic is not None:
        return tuple(spec.explicit_statistic)
    if spec.reward_kind == "distance":
        return tuple((a, b) for a, b in spec.reward_pairs)
    return tuple((p, None) for p in spec.reward_parents)


def statistic_names(terms) -> tuple[str, ...]:
    """``"a-b"`` for a difference term ``(a, b)``, ``"a"`` for a factor term ``(a, None)``."""
    return tuple(a if b is None else f"{a}-{b}" for a, b in terms)


def statistic_values(terms, factor_names, factors):
    """The statistic ``[..., len(terms)]`` of ground-truth ``factors`` ``[..., F]`` whose columns are ``factor_names``.

    Raises:
        ValueError: a term names a factor that is not among ``factor_names``.
    """
    import torch

    names = list(factor_names)
    missing = sorted({n for term in terms for n in term if n is not None and n not in names})
    if missing:
        raise ValueError(f"reward statistic names factor(s) {missing} that are not among {names}")
    columns = [factors[..., names.index(a)] - (factors[..., names.index(b)] if b is not None else 0.0)
               for a, b in terms]
    return torch.stack(columns, -1) if columns else factors.new_zeros((*factors.shape[:-1], 0))


def mist_set(spec: FactoredSpec) -> tuple[str, ...]:
    """MIST indices of the paper's Definition 1, as factor names.

    ``U = I1 | I2`` with ``I1`` the reward parents and ``I2`` the factors that
    are one-step parents of some factor in ``I1``.
    """
    keep = set(spec.reward_parents)
    for name in spec.reward_parents:
        keep.update(spec.parents_of(name))
    return tuple(n for n in spec.factor_names if n in keep)


def builtin_specs() -> dict[str, Path]:
    """Names and paths of the specs shipped with the package."""
    folder = resources.files("mist_torchrl.envs") / "specs"
    return {Path(str(p)).stem: Path(str(p)) for p in folder.iterdir() if str(p).endswith(".yaml")}


def _fail(field_name: str, message: str) -> None:
    raise SpecError(f"invalid factored spec field '{field_name}': {message}")


def _as_int(value: Any, field_name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(field_name, f"expected an integer >= {minimum}, got {value!r}")
    if value < minimum:
        _fail(field_name, f"expected an integer >= {minimum}, got {value}")
    return int(value)


def _as_float(value: Any, field_name: str, minimum: float, *, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(field_name, f"expected a number, got {value!r}")
    value = float(value)
    if value != value or value in (float("inf"), float("-inf")):
        _fail(field_name, f"expected a finite number, got {value}")
    if value < minimum or (strict and value == minimum):
        _fail(field_name, f"expected a number {'>' if strict else '>='} {minimum}, got {value}")
    return value


def _interval(raw: Any, where: str) -> tuple[float, float]:
    """A ``[low, high]`` pair inside ``[-1, 1]``."""
    if not isinstance(raw, (list, tuple)) or len(raw) != 2:
        _fail(where, f"expected [low, high], got {raw!r}")
    lo = _as_float(raw[0], f"{where}[0]", -1.0)
    hi = _as_float(raw[1], f"{where}[1]", -1.0)
    if not lo <= hi <= 1.0:
        _fail(where, f"expected -1 <= low <= high <= 1, got {list(raw)}")
    return lo, hi


def _reveal(raw: Any, where: str, name: str, observed: bool, names: list[str],
            action_dim: int) -> tuple[tuple[str, float, float], ...]:
    """The ``reveal`` conditions of factor ``name`` as ``((parent, low, high), ...)``."""
    if raw is None:
        return ()
    if observed:
        _fail(where, "only a hidden factor (observed: false) can have reveal conditions; an observed factor always shows")
    valid = [n for n in names if n != name] + [f"action:{i}" for i in range(action_dim)]
    if not isinstance(raw, Mapping) or not raw:
        _fail(where, f"expected a non-empty mapping like {{switch: [0.5, 1.0]}} over {', '.join(valid)}, got {raw!r}")
    out = []
    for key, interval in raw.items():
        if key not in valid:
            _fail(f"{where}.{key}", f"unknown condition; valid: {', '.join(valid)} (a factor cannot reveal itself)")
        lo, hi = _interval(interval, f"{where}.{key}")
        out.append((str(key), lo, hi))
    return tuple(out)


def _read(spec: str | Path | Mapping) -> tuple[dict, str]:
    if isinstance(spec, Mapping):
        return copy.deepcopy(dict(spec)), str(spec.get("name", "custom"))
    if not isinstance(spec, (str, Path)):
        raise SpecError(f"a factored spec must be a dict, a YAML path or a built-in name, got {type(spec).__name__}")
    builtins = builtin_specs()
    path = Path(spec)
    if str(spec) in builtins:
        path = builtins[str(spec)]
    elif not path.is_file():
        raise SpecError(
            f"factored spec '{spec}' is neither a YAML file nor a built-in spec; "
            f"built-in specs: {', '.join(sorted(builtins))}"
        )
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise SpecError(f"factored spec '{spec}' is not valid YAML: {err}".replace("\n", " ")) from None
    if not isinstance(data, dict):
        raise SpecError(f"factored spec '{spec}' must hold a mapping at the top level, got {type(data).__name__}")
    return data, str(data.get("name", path.stem))


def _check_fields(data: dict) -> None:
    """No unknown top-level field, every required one present."""
    unknown = sorted(set(data) - set(_TOP_FIELDS))
    if unknown:
        _fail(unknown[0], f"unknown field; valid fields: {', '.join(_TOP_FIELDS)}")
    for required in ("action_dim", "obs", "episode_length", "factors", "reward_parents"):
        if required not in data:
            _fail(required, "missing required field")


def _obs(obs: Any) -> tuple[str, int, int, float]:
    """The ``obs`` field as ``(kind, dim, pixel size, noise std)``."""
    if not isinstance(obs, Mapping):
        _fail("obs", f"expected a mapping like {{kind: vector, dim: 32}}, got {obs!r}")
    kind = obs.get("kind")
    if kind not in _OBS_KINDS:
        _fail("obs.kind", f"got {kind!r}; valid kinds: {', '.join(_OBS_KINDS)}")
    allowed_obs = {"vector": ("kind", "dim", "noise_std"), "pixels": ("kind", "size", "noise_std")}[kind]
    bad = sorted(set(obs) - set(allowed_obs))
    if bad:
        _fail(f"obs.{bad[0]}", f"unknown field for kind {kind}; valid fields: {', '.join(allowed_obs)}")
    obs_dim = _as_int(obs.get("dim", 32), "obs.dim", 1) if kind == "vector" else 0
    pixel_size = _as_int(obs.get("size", 64), "obs.size", 8) if kind == "pixels" else 0
    obs_noise_std = _as_float(obs.get("noise_std", 0.0), "obs.noise_std", 0.0)
    return kind, obs_dim, pixel_size, obs_noise_std


def _parents(parents: Any, where: str, valid_parents: list[str]) -> tuple[list[str], list[int]]:
    """A factor's ``parents`` list split into factor names and action indices."""
    if not isinstance(parents, (list, tuple)):
        _fail(f"{where}.parents", f"expected a list, got {parents!r}")
    factor_parents, action_parents = [], []
    for i, p in enumerate(parents):
        if p not in valid_parents:
            _fail(f"{where}.parents[{i}]", f"unknown parent {p!r}; valid parents: {', '.join(valid_parents)}")
        if p in factor_parents or (isinstance(p, str) and p.startswith("action:") and int(p[7:]) in action_parents):
            _fail(f"{where}.parents[{i}]", f"duplicate parent {p!r}")
        if p.startswith("action:"):
            action_parents.append(int(p[7:]))
        else:
            factor_parents.append(p)
    return factor_parents, action_parents


def _factor(n: str, entry: Any, names: list[str], action_dim: int) -> FactorSpec:
    """One entry of ``factors``, validated."""
    where = f"factors.{n}"
    if entry is None:
        entry = {}
    if not isinstance(entry, Mapping):
        _fail(where, f"expected a mapping with 'parents', got {entry!r}")
    bad = sorted(set(entry) - set(_FACTOR_FIELDS))
    if bad:
        _fail(f"{where}.{bad[0]}", f"unknown field; valid fields: {', '.join(_FACTOR_FIELDS)}")
    parents = entry.get("parents", [])
    valid_parents = names + [f"action:{i}" for i in range(action_dim)]
    factor_parents, action_parents = _parents(parents, where, valid_parents)
    static = entry.get("static", False)
    if not isinstance(static, bool):
        _fail(f"{where}.static", f"expected true or false, got {static!r}")
    if static and (action_parents or set(factor_parents) - {n}):
        _fail(f"{where}.parents", f"a static factor can only have itself as parent, got {list(parents)}")
    init = _interval(entry.get("init", [-1.0, 1.0]), f"{where}.init")
    observed = entry.get("observed", True)
    if not isinstance(observed, bool):
        _fail(f"{where}.observed", f"expected true or false, got {observed!r}")
    reveal = _reveal(entry.get("reveal"), f"{where}.reveal", n, observed, names, action_dim)
    return FactorSpec(
        name=n,
        observed=observed,
        reveal=reveal,
        factor_parents=tuple(factor_parents),
        action_parents=tuple(action_parents),
        static=static,
        noise_std=_as_float(entry.get("noise_std", 0.01), f"{where}.noise_std", 0.0),
        step=_as_float(entry.get("step", 0.1), f"{where}.step", 0.0, strict=True),
        init=init,
    )


def _factors(raw_factors: Any, action_dim: int) -> list[FactorSpec]:
    """The ``factors`` mapping, validated, in its order."""
    if not isinstance(raw_factors, Mapping) or not raw_factors:
        _fail("factors", f"expected a non-empty mapping of factor name -> {{parents: [...]}}, got {raw_factors!r}")
    names = list(raw_factors)
    for n in names:
        if not isinstance(n, str) or not n or n.startswith("action:"):
            _fail("factors", f"factor names must be non-empty strings not starting with 'action:', got {n!r}")
    return [_factor(n, raw_factors[n], names, action_dim) for n in names]


def _reward_parents(reward_parents: Any, names: list[str]) -> Any:
    """The ``reward_parents`` list, checked against the factor names."""
    if not isinstance(reward_parents, (list, tuple)) or not reward_parents:
        _fail("reward_parents", f"expected a non-empty list of factor names, got {reward_parents!r}")
    for i, p in enumerate(reward_parents):
        if p not in names:
            _fail(f"reward_parents[{i}]", f"unknown factor {p!r}; valid factors: {', '.join(names)}")
    if len(set(reward_parents)) != len(reward_parents):
        _fail("reward_parents", f"duplicate names in {list(reward_parents)}")
    return reward_parents


def _distance_pairs(reward: Mapping, reward_parents: Any) -> list[tuple[str, str]]:
    """The ``pairs`` of a ``distance`` reward; every reward parent must be in one."""
    bad = sorted(set(reward) - {"kind", "pairs"})
    if bad:
        _fail(f"reward.{bad[0]}", "unknown field for kind distance; valid fields: kind, pairs")
    raw_pairs = reward.get("pairs")
    if not isinstance(raw_pairs, (list, tuple)) or not raw_pairs:
        _fail("reward.pairs", f"expected a non-empty list of [factor, factor] pairs, got {raw_pairs!r}")
    pairs: list[tuple[str, str]] = []
    for i, pair in enumerate(raw_pairs):
        if not isinstance(pair, (list, tuple)) or len(pair) != 2 or pair[0] == pair[1]:
            _fail(f"reward.pairs[{i}]", f"expected two different factor names, got {pair!r}")
        for p in pair:
            if p not in reward_parents:
                _fail(f"reward.pairs[{i}]", f"{p!r} is not in reward_parents {list(reward_parents)}")
        pairs.append((pair[0], pair[1]))
    covered = {p for pair in pairs for p in pair}
    missing = [p for p in reward_parents if p not in covered]
    if missing:
        _fail("reward.pairs", f"reward parent(s) {missing} appear in no pair, so the reward would not depend on them")
    return pairs


def _reward_targets(reward: Mapping, reward_parents: Any) -> dict[str, float]:
    """The ``targets`` of a ``target`` reward (factor -> value in ``[-1, 1]``)."""
    bad = sorted(set(reward) - {"kind", "targets"})
    if bad:
        _fail(f"reward.{bad[0]}", "unknown field for kind target; valid fields: kind, targets")
    raw_targets = reward.get("targets", {}) or {}
    if not isinstance(raw_targets, Mapping):
        _fail("reward.targets", f"expected a mapping factor -> value, got {raw_targets!r}")
    targets: dict[str, float] = {}
    for k, v in raw_targets.items():
        if k not in reward_parents:
            _fail(f"reward.targets.{k}", f"not a reward parent; reward_parents: {', '.join(reward_parents)}")
        targets[k] = _as_float(v, f"reward.targets.{k}", -1.0)
        if targets[k] > 1.0:
            _fail(f"reward.targets.{k}", f"expected a value in [-1, 1], got {targets[k]}")
    return targets


def _reward(reward: Any, reward_parents: Any) -> tuple[str, list[tuple[str, str]], dict[str, float]]:
    """The ``reward`` field as ``(kind, pairs, targets)``."""
    if not isinstance(reward, Mapping):
        _fail("reward", f"expected a mapping like {{kind: target}}, got {reward!r}")
    reward_kind = reward.get("kind")
    if reward_kind not in _REWARD_KINDS:
        _fail("reward.kind", f"got {reward_kind!r}; valid kinds: {', '.join(_REWARD_KINDS)}")
    if reward_kind == "distance":
        return reward_kind, _distance_pairs(reward, reward_parents), {}
    return reward_kind, [], _reward_targets(reward, reward_parents)


def _statistic(raw: Any, names: list[str]) -> tuple[StatisticTerm, ...] | None:
    """The optional ``reward_statistic`` field: factor names and ``[a, b]`` differences (``None`` when absent)."""
    if raw is None:
        return None
    expected = "a factor name or a [factor, factor] pair (their difference)"
    if not isinstance(raw, (list, tuple)) or not raw:
        _fail("reward_statistic", f"expected a non-empty list, each entry {expected}, got {raw!r}")
    terms: list[StatisticTerm] = []
    for i, entry in enumerate(raw):
        where = f"reward_statistic[{i}]"
        if isinstance(entry, str):
            term = (entry, None)
        elif isinstance(entry, (list, tuple)) and len(entry) == 2 and all(isinstance(n, str) for n in entry):
            if entry[0] == entry[1]:
                _fail(where, f"expected two different factor names, got {list(entry)!r}")
            term = (entry[0], entry[1])
        else:
            _fail(where, f"expected {expected}, got {entry!r}")
        for n in term:
            if n is not None and n not in names:
                _fail(where, f"unknown factor {n!r}; valid factors: {', '.join(names)}")
        if term in terms:
            _fail(where, f"duplicate entry {entry!r}")
        terms.append(term)
    return tuple(terms)


def load_spec(spec: str | Path | Mapping | FactoredSpec) -> FactoredSpec:
    """Parse and validate a spec given as a dict, a YAML path or a built-in name.

    Raises:
        SpecError: one message naming the first bad field.

    Examples:
        >>> spec = load_spec("default")
        >>> spec.mist_factors
        ('agent_x', 'agent_y', 'goal_x', 'goal_y')
    """
    if isinstance(spec, FactoredSpec):
        return spec
    data, name = _read(spec)
    _check_fields(data)
    action_dim = _as_int(data["action_dim"], "action_dim", 1)
    episode_length = _as_int(data["episode_length"], "episode_length", 1)
    seed = _as_int(data.get("seed", 0), "seed", 0)
    draws = data.get("draws", "joint")
    if draws not in _DRAWS:
        _fail("draws", f"got {draws!r}; valid values: {', '.join(_DRAWS)}")
    kind, obs_dim, pixel_size, obs_noise_std = _obs(data["obs"])
    factors = _factors(data["factors"], action_dim)
    names = [f.name for f in factors]
    reward_parents = _reward_parents(data["reward_parents"], names)
    reward_kind, pairs, targets = _reward(data.get("reward", {"kind": "target"}), reward_parents)
    statistic = _statistic(data.get("reward_statistic"), names)
    for p in reward_parents:
        if reward_kind == "target" and factors[names.index(p)].static:
            _fail(
                "reward_parents",
                f"static factor {p!r} cannot be a reward parent of a 'target' reward (nothing could change it); "
                "pair it with a controllable factor in a 'distance' reward instead",
            )
    return FactoredSpec(
        name=name,
        action_dim=action_dim,
        obs_kind=kind,
        obs_dim=obs_dim,
        pixel_size=pixel_size,
        obs_noise_std=obs_noise_std,
        episode_length=episode_length,
        factors=tuple(factors),
        reward_parents=tuple(reward_parents),
        reward_kind=reward_kind,
        reward_pairs=tuple(pairs),
        reward_targets=targets,
        seed=seed,
        explicit_statistic=statistic,
        draws=draws,
    )


def spec_dict(spec: FactoredSpec) -> dict:
    """The plain-data form of ``spec`` (what a YAML file holds): :func:`load_spec` reads it back to an equal spec.

    For a config or a log that must hold plain data, e.g. one task of :func:`sequence_specs` written out.

    Examples:
        >>> spec = load_spec("default")
        >>> load_spec(spec_dict(spec)) == spec
        True
    """
    obs = {"kind": spec.obs_kind, "noise_std": spec.obs_noise_std}
    obs.update({"dim": spec.obs_dim} if spec.obs_kind == "vector" else {"size": spec.pixel_size})
    factors = {}
    for f in spec.factors:
        entry = {"parents": [*f.factor_parents, *(f"action:{a}" for a in f.action_parents)], "static": f.static,
                 "noise_std": f.noise_std, "step": f.step, "init": list(f.init), "observed": f.observed}
        if f.reveal:
            entry["reveal"] = {src: [lo, hi] for src, lo, hi in f.reveal}
        factors[f.name] = entry
    if spec.reward_kind == "distance":
        reward = {"kind": "distance", "pairs": [list(pair) for pair in spec.reward_pairs]}
    else:
        reward = {"kind": "target", "targets": dict(spec.reward_targets)}
    out = {"name": spec.name, "action_dim": spec.action_dim, "obs": obs, "episode_length": spec.episode_length,
           "factors": factors, "reward_parents": list(spec.reward_parents), "reward": reward, "seed": spec.seed,
           "draws": spec.draws}
    if spec.explicit_statistic is not None:
        out["reward_statistic"] = [a if b is None else [a, b] for a, b in spec.explicit_statistic]
    return out
