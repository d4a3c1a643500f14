"""What every recipe does with its hydra config before any compute: refuse unknown groups, options and keys,
check values (one line naming the key and the valid values), and run one job."""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from mist_torchrl.envs import (
    SpecError,
)
from mist_torchrl.training.checkpoint import resolve_checkpoint as _resolve_checkpoint

CONFIG_DIR = Path(__file__).resolve().parent / "config"


class ConfigError(ValueError):
    """A bad command-line override or config value (one line, names the key)."""


# --------------------------------------------------------------------------- checks
def _group_options(group: str, config_dir: Path = CONFIG_DIR) -> list[str]:
    return sorted(p.stem for p in (config_dir / group).glob("*.yaml"))


def _groups(config_dir: Path) -> tuple[str, ...]:
    return tuple(sorted(p.name for p in config_dir.iterdir() if p.is_dir() and list(p.glob("*.yaml"))))


def _concrete_override_sets(overrides) -> list[list]:
    """Sweep overrides (``seed=0,1,2``, ``range(..)``) as concrete override lists: the first value of every
    sweep, then each further value of one sweep at a time (every value checked, not every combination)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    values = []
    for o in overrides:
        if not o.is_sweep_override():
            values.append([o])
            continue
        try:
            options = list(o.sweep_string_iterator())
        except Exception:  # glob() sweeps need hydra's config loader
            raise ConfigError(f"cannot check the sweep {o.input_line!r} before running; list its values "
                              f"(key=a,b,c) or use range(start,stop)") from None
        prefix = "++" if o.is_force_add() else "+" if o.is_add() else ""
        values.append([parser.parse_override(f"{prefix}{o.key_or_group}={v}") for v in options])
    first = [v[0] for v in values]
    sets = [first]
    for i, options in enumerate(values):
        sets += [first[:i] + [v] + first[i + 1:] for v in options[1:]]
    return sets


def check_overrides(argv: list[str], *, config_dir: Path = CONFIG_DIR, config_name: str = "config",
                    validate=None) -> list[DictConfig]:
    """Reject unknown groups, options and keys before hydra composes anything.

    Sweeps (``-m seed=0,1,2``) are checked value by value. ``+key=value`` (hydra's append) is refused
    for any key outside ``hydra.``: the recipe reads only the keys of its config, so an appended one
    (a typo such as ``+optim.lrr``) would be silently ignored.

    ``config_dir`` / ``config_name``: the recipe's hydra config (its groups are the folders of
    ``config_dir``); ``validate``: the recipe's value checks (default: none, the keys only).

    Returns:
        The composed config of each concrete override set (one without a sweep).

    Raises:
        ConfigError: one line naming the bad key or value and the valid choices.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    args = [a for a in argv if not a.startswith("-") or a.startswith("++")]
    try:
        overrides = OverridesParser.create().parse_overrides(args)
    except Exception as err:  # hydra's parser error is multi-line
        raise ConfigError(f"cannot parse overrides {args}: {str(err).splitlines()[0]}") from None
    return [_check_concrete_overrides(concrete, config_dir, config_name, validate or (lambda cfg: None))
            for concrete in _concrete_override_sets(overrides)]


def _compose(config_name: str, overrides: list[str]) -> DictConfig:
    """hydra's ``compose``, its composition errors (a mapping given for a list, a key set inside a leaf) as one
    line naming the override and why."""
    from hydra import compose
    from hydra.errors import ConfigCompositionException

    try:
        return compose(config_name, overrides=overrides)
    except ConfigCompositionException as err:
        lines = [str(e).strip().splitlines()[0].rstrip(".") for e in (err, err.__cause__)
                 if e is not None and str(e).strip()]
        raise ConfigError(": ".join(lines)) from None


_BASES: dict[tuple, DictConfig] = {}  # (config dir, config name, group overrides) -> the config they compose


def _check_concrete_overrides(overrides, config_dir: Path, config_name: str, validate) -> DictConfig:
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    groups = _groups(config_dir)
    group_overrides = []
    for o in overrides:
        key = o.key_or_group
        if key in groups:
            value = o.value()
            options = _group_options(key, config_dir)
            if value not in options:
                raise ConfigError(f"unknown {key} {value!r}; valid choices for {key}: {', '.join(options)}")
            group_overrides.append(o.input_line.lstrip("+"))
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        key = (str(config_dir), config_name, tuple(group_overrides))
        if key not in _BASES:  # read only: the keys the overrides may set (a grid checks hundreds of runs)
            _BASES[key] = _compose(config_name, group_overrides)
        base = _BASES[key]
        for o in overrides:
            key = o.key_or_group
            if key in groups or key.startswith(("hydra.", "hydra/")):  # hydra/launcher=joblib: hydra checks its own
                continue
            parent, _, leaf = key.rpartition(".")
            node = OmegaConf.select(base, parent) if parent else base
            exists = isinstance(node, DictConfig) and leaf in node
            if o.is_add() and exists:
                raise ConfigError(f"{o.input_line!r}: {key!r} is already in the config; set it with {key}=...")
            if not exists:
                where = f"'{parent}'" if parent else "the top level"
                valid = ", ".join(sorted(node.keys())) if isinstance(node, DictConfig) else "(not a section)"
                added = " (a '+' key is one the recipe never reads)" if o.is_add() or o.is_force_add() else ""
                raise ConfigError(f"unknown config key {key!r}{added}; valid keys at {where}: {valid}")
        cfg = _compose(config_name, [o.input_line.lstrip("+") for o in overrides
                                     if not o.key_or_group.startswith(("hydra.", "hydra/"))])
    GlobalHydra.instance().clear()
    validate(cfg)
    return cfg


def check_writable_file(path: str) -> None:
    """Fail now, not after training, when ``eval.out`` cannot be written: create its folder and probe it."""
    target = Path(path)
    if target.is_dir():
        raise ConfigError(f"eval.out={path!r} is a folder; give the path of a JSON file to write")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=target.parent, prefix=".write-check-"):
            pass
    except OSError as err:
        raise ConfigError(f"eval.out={path!r} cannot be written: {err.strerror or err} "
                          f"(folder {str(target.parent)!r})") from None


def library_check(check, section: str, *args, **kwargs) -> None:
    """Run a library's own argument check (``check(*args, **kwargs)``, the one its constructor runs); its
    ``ValueError``, which names the argument as the config names the key, becomes a :class:`ConfigError` naming the
    key in ``section`` (e.g. ``"mist."``): one check, in the library, with the recipe's one-line message."""
    try:
        check(*args, **kwargs)
    except ValueError as err:
        raise ConfigError(f"{section}{err}") from None


def need(cond: bool, key: str, value, rule: str) -> None:
    if not cond:
        raise ConfigError(f"{key}={value!r} is out of range: {rule}")


def positive_int(cfg: DictConfig, key: str, minimum: int = 1) -> None:
    value = OmegaConf.select(cfg, key)
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= minimum
    need(ok, key, value, f"must be an integer >= {minimum}")


def number(cfg: DictConfig, key: str, low: float, high: float = math.inf, *, open_low: bool = False) -> None:
    value = OmegaConf.select(cfg, key)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if open_low else value >= low) and value <= high
    need(ok, key, value, f"must be a number in {'(' if open_low else '['}{low}, {high}]")


def run_cli(argv: list[str], **kwargs) -> None:
    """Validate ``argv`` overrides (``kwargs``: see :func:`check_overrides`); on a bad one print one line and
    exit with status 2."""
    try:
        check_overrides(argv, **kwargs)
    except (ConfigError, SpecError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


def run_job(cfg: DictConfig, *, validate, train) -> None:
    """One hydra job: ``validate(cfg)`` then ``train(cfg)``. A :class:`ConfigError` prints one line and exits
    with status 2, a non-finite loss (``NonFiniteLossError``) with status 1."""
    from mist_torchrl.training import NonFiniteLossError

    try:
        validate(cfg)
        train(cfg)
    except (ConfigError, NonFiniteLossError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2 if isinstance(err, ConfigError) else 1)


def in_run_folder(cfg: DictConfig, run_dir, body) -> dict:
    """``body(cfg, envs, run_dir)`` in ``run_dir`` (default: hydra's run folder), with an ``ExitStack`` that
    closes every env the body enters into it (``ParallelEnv`` workers included) on the way out, error or
    not, so runs in one process (a hydra sweep, a notebook) leave nothing behind."""
    import contextlib

    from hydra.core.hydra_config import HydraConfig

    run_dir = Path(run_dir) if run_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as envs:
        return body(cfg, envs, run_dir)


# --------------------------------------------------------------------------- builders
def resolve_device(cfg: DictConfig) -> torch.device:
    if cfg.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(cfg.device)


def resolve_checkpoint(path: str | Path, *, readable: bool = False) -> Path:
    try:
        return _resolve_checkpoint(path, readable=readable)
    except (FileNotFoundError, ValueError) as err:
        raise ConfigError(f"resume={str(path)!r}: {err}") from None
