"""Builders and checks for ``mist_dreamer.py`` (the only place hydra configs are read)."""

from __future__ import annotations

import math
import os
import sys
import tempfile
from pathlib import Path

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from torchrl.collectors import Collector
from torchrl.data import ReplayBuffer
from torchrl.envs.utils import ExplorationType
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3Optimizer

from mist_torchrl import keys
from mist_torchrl.agent import make_agent
from mist_torchrl.checkpoint import resolve_checkpoint as _resolve_checkpoint
from mist_torchrl.envs import (
    SUITES,
    DistractorTransform,
    FactoredPOMDPEnv,
    MissingDependencyError,
    SpecError,
    add_recurrent_primer,
    builtin_specs,
    canonical_task,
    load_spec,
    make_env,
    suite_tasks,
)
from mist_torchrl.optim import ForeachDreamerV3Optimizer
from mist_torchrl.replay import sequence_replay_buffer
from mist_torchrl.structure.mask import GATES
from mist_torchrl.training import compile_networks
from mist_torchrl.world_model import latent_blocks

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
    ``config_dir``); ``validate``: the recipe's value checks (default: :func:`validate_config`).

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
    return [_check_concrete_overrides(concrete, config_dir, config_name, validate or validate_config)
            for concrete in _concrete_override_sets(overrides)]


def _check_concrete_overrides(overrides, config_dir: Path, config_name: str, validate) -> DictConfig:
    from hydra import compose, initialize_config_dir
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
        base = compose(config_name, overrides=group_overrides)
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
        cfg = compose(config_name, overrides=[o.input_line.lstrip("+") for o in overrides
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


def validate_env(cfg: DictConfig) -> None:
    """Check ``env.*``, ``device`` and ``seed`` (what every recipe reads); raise :class:`ConfigError`."""
    need(cfg.env.name in SUITES, "env", cfg.env.name, f"valid suites: {', '.join(SUITES)}")
    if cfg.env.name == "factored":
        if cfg.env.spec is None:
            names = sorted(builtin_specs())
            need(cfg.env.task in names, "env.task", cfg.env.task, f"valid factored tasks: {', '.join(names)}")
        else:
            try:
                load_spec(str(cfg.env.spec))
            except SpecError as err:
                raise ConfigError(f"env.spec={cfg.env.spec!r}: {err}") from None
    else:
        try:
            tasks = suite_tasks(cfg.env.name)
        except MissingDependencyError as err:
            raise ConfigError(str(err)) from None
        also = " (or robosuite's own names: Lift, PickPlaceCan, Stack, any case)" if cfg.env.name == "robosuite" else ""
        need(canonical_task(cfg.env.name, cfg.env.task) in tasks, "env.task", cfg.env.task,
              f"valid {cfg.env.name} tasks: {', '.join(tasks)}{also}")
        need(isinstance(cfg.env.from_pixels, bool), "env.from_pixels", cfg.env.from_pixels, "valid choices: true, false")
        need(isinstance(cfg.env.parallel, bool), "env.parallel", cfg.env.parallel, "valid choices: true, false")
        if "batched" in cfg.env:  # env=dmc: BatchedDMControlEnv instead of SerialEnv (env.parallel=true wins)
            need(isinstance(cfg.env.batched, bool), "env.batched", cfg.env.batched, "valid choices: true, false")
        positive_int(cfg, "env.action_repeat")
        if cfg.env.max_episode_steps is not None:
            positive_int(cfg, "env.max_episode_steps")
        for key in ("env.render.width", "env.render.height"):
            positive_int(cfg, key)
        need(isinstance(cfg.env.render.fast, bool), "env.render.fast", cfg.env.render.fast, "valid choices: true, false")
        need(cfg.env.task_descriptor in ("none", "minilm", "roberta"), "env.task_descriptor",
              cfg.env.task_descriptor, "valid choices: none, minilm, roberta")
        if cfg.env.name == "robosuite":
            positive_int(cfg, "env.horizon")
            if cfg.env.probe_variant is not None:
                need(canonical_task(cfg.env.name, cfg.env.task) == "probe", "env.probe_variant",
                      cfg.env.probe_variant, "applies to env.task=probe only")
                ok = isinstance(cfg.env.probe_variant, int) and 0 <= cfg.env.probe_variant <= 9
                need(ok, "env.probe_variant", cfg.env.probe_variant, "must be an integer in [0, 9] or null")
    for key in ("env.distractors.random_walks", "env.distractors.oscillators", "env.distractors.controllable"):
        positive_int(cfg, key, minimum=0)
    need(cfg.env.distractors.mode in ("append", "mix"), "env.distractors.mode", cfg.env.distractors.mode,
          "valid choices: append, mix")
    need(cfg.device in ("auto", "cpu", "cuda"), "device", cfg.device, "valid choices: auto, cpu, cuda")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device='cuda' but no CUDA device is available; valid choices here: auto, cpu")
    need(isinstance(cfg.seed, int) and not isinstance(cfg.seed, bool) and cfg.seed >= 0, "seed", cfg.seed,
          "must be an integer >= 0")


EXPLORATION = ("none", "random", "diayn", "metra", "mist", "plan2explore", "curious_replay")


def warmup_frames(cfg: DictConfig) -> int:
    """The env steps collected before the first update: one trajectory of ``seq_len`` steps in some env row, at
    least ``collector.init_random_frames`` and one batch's worth of steps."""
    B, T = cfg.replay_buffer.batch_size, cfg.replay_buffer.seq_len
    return max(cfg.collector.init_random_frames, B * T, T * cfg.collector.num_envs)


def exploration_frames(cfg: DictConfig) -> int:
    """Env steps of the probing phase: ``exploration.fraction`` of ``collector.total_frames`` in whole collector
    batches (0 for ``exploration.method=none``)."""
    c, e = cfg.collector, cfg.exploration
    if e.method == "none":
        return 0
    return int(e.fraction * c.total_frames) // c.frames_per_batch * c.frames_per_batch


def mist_probe_factors(cfg: DictConfig, spec) -> list[str]:
    """``exploration.mist.factors`` as a list of the factored spec's factors."""
    from mist_torchrl.exploration.probing import choose_factors

    return choose_factors(cfg.exploration.mist.factors, spec)


def mist_lengths(cfg: DictConfig, env) -> dict:
    """``exploration.mist.rollout_length`` / ``segment_window`` with ``auto`` resolved on the factored POMDP
    ``env`` (:func:`mist_torchrl.exploration.probing.resolve_mist_lengths`), and the ``reveal_horizon``."""
    from mist_torchrl.exploration.probing import resolve_mist_lengths

    m = cfg.exploration.mist
    base = getattr(env, "base_env", env)
    return resolve_mist_lengths(base, factors=mist_probe_factors(cfg, base.spec_), segment_length=m.segment_length,
                                rollout_length=m.rollout_length, segment_window=m.segment_window)


def validate_exploration(cfg: DictConfig) -> None:
    """Check ``exploration.*`` (the probing phase before DreamerV3's collection)."""
    e, c = cfg.exploration, cfg.collector
    need(e.method in EXPLORATION, "exploration.method", e.method, f"valid choices: {', '.join(EXPLORATION)}")
    f = e.fraction
    need(isinstance(f, (int, float)) and not isinstance(f, bool) and math.isfinite(f) and 0.0 <= f < 1.0,
         "exploration.fraction", f, "must be a number in [0, 1)")
    if e.method == "none":
        return
    pixels = bool(cfg.env.get("from_pixels")) or (cfg.env.name == "factored" and cfg.env.spec is None
                                                   and cfg.env.task == "pixels")
    need(not pixels, "exploration.method", e.method,
         "the exploration networks read the state observation, and this env gives pixels; "
         "use a state task or exploration.method=none")
    need(exploration_frames(cfg) > 0, "exploration.fraction", f,
         f"leaves no collector batch of collector.frames_per_batch={c.frames_per_batch} of "
         f"collector.total_frames={c.total_frames} for exploration.method={e.method}")
    for key in ("skills.num_cells", "skills.depth", "skills.batch_size", "skills.every", "plan2explore.hidden"):
        positive_int(cfg, f"exploration.{key}")
    positive_int(cfg, "exploration.skills.dim", minimum=2)
    positive_int(cfg, "exploration.plan2explore.members", minimum=2)
    number(cfg, "exploration.skills.lr", 0.0, 1.0, open_low=True)
    number(cfg, "exploration.skills.utd_ratio", 0.0, open_low=True)
    need(e.skills.input in SKILL_INPUTS, "exploration.skills.input", e.skills.input,
         f"valid choices: {', '.join(SKILL_INPUTS)}")
    number(cfg, "exploration.skills.latent_updates_per_frame", 0.0, open_low=True)
    if e.method != "mist":
        return
    need(cfg.env.name == "factored", "exploration.method", e.method,
         f"mist scores skills by interventions (FactoredPOMDPEnv.reset_with): env=factored only, got env={cfg.env.name}")
    need(c.num_envs >= 4 and c.num_envs % 2 == 0 and c.workers == 1, "collector.num_envs", c.num_envs,
         "exploration.method=mist needs an even number >= 4 in one process (two intervention rollouts at each of "
         "num_envs / 2 values)")
    m = e.mist
    for key in ("candidates", "keep", "segment_length", "encoder_updates"):
        positive_int(cfg, f"exploration.mist.{key}")
    number(cfg, "exploration.mist.probing_fraction", 0.0, 1.0, open_low=True)
    number(cfg, "exploration.mist.separability_weight", 0.0)
    need(m.keep <= m.candidates, "exploration.mist.keep", m.keep, f"at most exploration.mist.candidates={m.candidates}")
    length = m.rollout_length
    need(length == "auto" or (isinstance(length, int) and not isinstance(length, bool) and length >= 1),
         "exploration.mist.rollout_length", length, "auto (from the spec's reveal horizon) or an integer >= 1")
    window = m.segment_window
    need(window in ("auto", None) or (isinstance(window, int) and not isinstance(window, bool)
                                      and window >= m.segment_length), "exploration.mist.segment_window", window,
         f"auto, null (the whole rollout) or an integer >= exploration.mist.segment_length={m.segment_length}")
    from mist_torchrl.exploration import probing

    need(m.scoring in probing.SCORINGS, "exploration.mist.scoring", m.scoring,
         f"valid choices: {', '.join(probing.SCORINGS)}")
    need(m.scoring_encoder in ("auto", *probing.SCORING_ENCODERS), "exploration.mist.scoring_encoder",
         m.scoring_encoder, f"valid choices: auto, {', '.join(probing.SCORING_ENCODERS)}")
    need(m.scoring_split in ("auto", *probing.SCORING_SPLITS), "exploration.mist.scoring_split", m.scoring_split,
         f"valid choices: auto, {', '.join(probing.SCORING_SPLITS)}")
    if m.scoring_split == "heldout":
        need(m.scoring == "joint", "exploration.mist.scoring_split", "heldout", "needs exploration.mist.scoring=joint")
        need(probing.heldout_envs_ok(c.num_envs), "collector.num_envs", c.num_envs,
             "exploration.mist.scoring_split=heldout needs a multiple of 4, at least 8 (two paired rollout sets "
             "per candidate)")
    if m.scoring_encoder == "library":
        need(m.separability_weight > 0 and m.scoring == "joint", "exploration.mist.scoring_encoder", "library",
             "needs exploration.mist.separability_weight > 0 (the library's encoder) and "
             "exploration.mist.scoring=joint (its segments)")
    spec = load_spec(str(cfg.env.spec) if cfg.env.spec is not None else cfg.env.task)
    if m.factors not in ("all", "hidden"):
        need(isinstance(m.factors, ListConfig) and len(m.factors) > 0, "exploration.mist.factors", m.factors,
             f"all, hidden, or a list of {', '.join(spec.factor_names)}")
        for name in m.factors:
            need(name in spec.factor_names, "exploration.mist.factors", name,
                 f"unknown factor; valid factors: {', '.join(spec.factor_names)}")
    factors = mist_probe_factors(cfg, spec)
    need(len(factors) > 0, "exploration.mist.factors", m.factors, f"factored/{spec.name} has no hidden factors")
    lengths = mist_lengths(cfg, FactoredPOMDPEnv(spec, num_envs=1))
    need(m.segment_length <= lengths["rollout_length"], "exploration.mist.segment_length", m.segment_length,
         f"at most exploration.mist.rollout_length={lengths['rollout_length']}")
    need(lengths["rollout_length"] <= spec.episode_length, "exploration.mist.rollout_length", m.rollout_length,
         f"valid 1..{spec.episode_length}")
    need(lengths["segment_window"] is None or lengths["segment_window"] <= lengths["rollout_length"],
         "exploration.mist.segment_window", m.segment_window,
         f"at most exploration.mist.rollout_length={lengths['rollout_length']}")
    frames = exploration_frames(cfg)
    scoring = probing.scoring_frames(m.scoring, candidates=m.candidates, factors=len(factors), num_envs=c.num_envs,
                                     rollout_length=lengths["rollout_length"])
    split = probing.mist_phase_frames(frames, frames_per_batch=c.frames_per_batch,
                                      probing_fraction=m.probing_fraction, scoring=scoring)
    need(split["library"] > 0, "exploration.mist.probing_fraction", m.probing_fraction,
         f"leaves no collector batch of the {frames}-step probing phase for the skill library")
    need(split["probing"] >= 0, "exploration.mist.candidates", m.candidates,
         f"the scoring rollouts ({scoring} steps) exceed mist's share of the {frames}-step probing phase "
         f"({frames - split['library']}); lower exploration.mist.candidates / rollout_length, "
         + ("use exploration.mist.scoring=joint, " if m.scoring == "per_factor" else "")
         + "raise exploration.mist.probing_fraction or exploration.fraction")


def validate_config(cfg: DictConfig) -> None:
    """Check every value ``mist_dreamer.py`` reads; raise :class:`ConfigError` on the first bad one."""
    validate_env(cfg)
    if cfg.env.name == "factored":
        spec = load_spec(str(cfg.env.spec) if cfg.env.spec is not None else cfg.env.task)
        seq_len = cfg.replay_buffer.seq_len
        if isinstance(seq_len, int) and seq_len > spec.episode_length:  # sequences stay within one episode
            raise ConfigError(f"replay_buffer.seq_len={seq_len} is longer than an episode of factored/"
                              f"{spec.name} ({spec.episode_length} steps); valid: 1..{spec.episode_length}")
    need(isinstance(cfg.mist.enabled, bool), "mist.enabled", cfg.mist.enabled, "valid choices: true, false")
    for key in ("mist.mask",):
        need(isinstance(OmegaConf.select(cfg, key), bool), key, OmegaConf.select(cfg, key), "valid choices: true, false")
    need(cfg.mist.cover in ("both", "belief", "state"), "mist.cover", cfg.mist.cover,
          "valid choices: both, belief, state")
    need(cfg.mist.gate in GATES, "mist.gate", cfg.mist.gate, f"valid choices: {', '.join(GATES)}")
    if cfg.mist.gate == "block" and cfg.networks.independent_blocks is not True:
        raise ConfigError("mist.gate=block gates whole latent blocks; it needs networks.independent_blocks=true")
    need(cfg.mist.latent in LATENTS, "mist.latent", cfg.mist.latent, f"valid choices: {', '.join(LATENTS)}")
    need(isinstance(cfg.mist.decoder_task_grad, bool), "mist.decoder_task_grad", cfg.mist.decoder_task_grad,
          "valid choices: true, false")
    number(cfg, "mist.task_fraction", 0.0, 1.0, open_low=True)
    number(cfg, "mist.task_kl", 0.0)
    need(cfg.mist.world_model_heads in ("task", "latent"), "mist.world_model_heads", cfg.mist.world_model_heads,
          "valid choices: task, latent")
    need(isinstance(cfg.mist.projected, bool), "mist.projected", cfg.mist.projected, "valid choices: true, false")
    number(cfg, "mist.projection_decay", 0.0)
    number(cfg, "mist.rate", 0.0)
    need(cfg.mist.projection_init in ("identity", "small"), "mist.projection_init", cfg.mist.projection_init,
          "valid choices: identity, small")
    need(isinstance(cfg.mist.units, bool), "mist.units", cfg.mist.units, "valid choices: true, false")
    positive_int(cfg, "mist.units_horizon")
    number(cfg, "mist.units_weight", 0.0)
    if cfg.mist.enabled and cfg.mist.units and cfg.mist.projected:
        raise ConfigError("mist.units=true and mist.projected=true are two different maps under the mask: choose one")
    if cfg.mist.enabled and cfg.mist.units and (cfg.mist.cover != "both" or not cfg.mist.mask
                                                or cfg.mist.reads != "latent"):
        raise ConfigError(f"mist.units=true maps every latent coordinate to the units: it needs mist.cover=both (got "
                          f"{cfg.mist.cover}), mist.mask=true (got {cfg.mist.mask}) and mist.reads=latent (got "
                          f"{cfg.mist.reads})")
    if cfg.mist.enabled and cfg.mist.projected and (cfg.mist.cover != "both" or not cfg.mist.mask
                                                    or cfg.mist.reads != "latent"):
        raise ConfigError(f"mist.projected=true mixes every latent coordinate: it needs mist.cover=both (got "
                          f"{cfg.mist.cover}), mist.mask=true (got {cfg.mist.mask}) and mist.reads=latent (got "
                          f"{cfg.mist.reads})")
    need(cfg.mist.reads in ("task", "latent"), "mist.reads", cfg.mist.reads, "valid choices: task, latent")
    if cfg.mist.enabled and cfg.mist.reads == "task" and cfg.mist.latent != "split":
        raise ConfigError("mist.reads=task needs a task part: mist.latent=split (or use mist.reads=latent)")
    if cfg.mist.enabled and cfg.mist.latent == "split":
        if cfg.networks.independent_blocks:
            raise ConfigError("networks.independent_blocks=true and mist.latent=split are two latent structures; "
                              "set mist.latent=stock to use independent blocks")
        k = cfg.networks.num_blocks
        need(k >= 2, "networks.num_blocks", k, "mist.latent=split needs at least 2 blocks (task part and rest)")
        task = split_task_blocks(cfg)
        need(0 < task < k, "mist.task_fraction", cfg.mist.task_fraction,
              f"with networks.num_blocks={k} it must leave at least one block to each part (got {task} task blocks)")
        for key in ("networks.hidden_dim", "networks.num_categoricals"):
            need(OmegaConf.select(cfg, key) % k == 0, key, OmegaConf.select(cfg, key),
                  f"must be a multiple of networks.num_blocks={k} with mist.latent=split")
    for key in ("mist.sufficiency", "mist.mi_weight", "mist.sparsity"):
        number(cfg, key, 0.0)
    need(cfg.mist.imagination_reward in ("masked", "world_model"), "mist.imagination_reward",
          cfg.mist.imagination_reward, "valid choices: masked, world_model")
    positive_int(cfg, "mist.sufficiency_horizon")
    need(cfg.mist.descriptor in ("auto", "reward", "task"), "mist.descriptor", cfg.mist.descriptor,
          "valid choices: auto, reward, task")
    if cfg.mist.descriptor == "task" and OmegaConf.select(cfg, "env.task_descriptor", default="none") in (None, "none"):
        raise ConfigError("mist.descriptor=task needs an encoded instruction: set env.task_descriptor=minilm|roberta "
                          "(suites with instructions), or use mist.descriptor=reward")
    if isinstance(cfg.replay_buffer.seq_len, int) and cfg.mist.sufficiency_horizon > cfg.replay_buffer.seq_len:
        raise ConfigError(f"mist.sufficiency_horizon={cfg.mist.sufficiency_horizon} is longer than the replayed "
                          f"sequences (replay_buffer.seq_len={cfg.replay_buffer.seq_len}); valid: 1..{cfg.replay_buffer.seq_len}")
    number(cfg, "mist.schedule_start", 0.0, 0.99)
    number(cfg, "mist.schedule_end", 0.0, 1.0, open_low=True)
    need(cfg.mist.schedule_end > cfg.mist.schedule_start, "mist.schedule_end", cfg.mist.schedule_end,
          f"it must be above mist.schedule_start={cfg.mist.schedule_start}")
    number(cfg, "mist.lr", 0.0, 1.0, open_low=True)
    for key in ("collector.total_frames", "collector.num_envs", "collector.frames_per_batch",
                "replay_buffer.size", "replay_buffer.batch_size", "replay_buffer.seq_len", "eval.episodes",
                "loss.imagination_horizon"):
        positive_int(cfg, key)
    for key in ("collector.init_random_frames", "optim.warmup_steps", "eval.every", "checkpoint.every", "checkpoint.keep",
                "eval.probe_episodes"):
        positive_int(cfg, key, minimum=0)
    for key in ("networks.hidden_dim", "networks.rnn_hidden_dim", "networks.num_categoricals",
                "networks.num_classes", "networks.obs_embed_dim", "networks.mlp_layers", "networks.num_blocks",
                "networks.cnn_depth"):
        positive_int(cfg, key)
    need(cfg.collector.frames_per_batch % cfg.collector.num_envs == 0, "collector.frames_per_batch",
          cfg.collector.frames_per_batch, f"must be a multiple of collector.num_envs={cfg.collector.num_envs}")
    validate_collector(cfg)
    validate_exploration(cfg)
    need(cfg.networks.rnn_hidden_dim % cfg.networks.num_blocks == 0, "networks.rnn_hidden_dim",
          cfg.networks.rnn_hidden_dim, f"must be a multiple of networks.num_blocks={cfg.networks.num_blocks}")
    need(isinstance(cfg.networks.independent_blocks, bool), "networks.independent_blocks",
          cfg.networks.independent_blocks, "valid choices: true, false")
    if cfg.networks.independent_blocks:
        for key in ("networks.hidden_dim", "networks.num_categoricals"):
            need(OmegaConf.select(cfg, key) % cfg.networks.num_blocks == 0, key, OmegaConf.select(cfg, key),
                  f"must be a multiple of networks.num_blocks={cfg.networks.num_blocks} with independent blocks")
    rb, c = cfg.replay_buffer, cfg.collector
    for key in ("replay_buffer.memmap", "replay_buffer.pixels_once"):
        need(isinstance(OmegaConf.select(cfg, key), bool), key, OmegaConf.select(cfg, key), "valid choices: true, false")
    need(rb.size >= rb.batch_size * rb.seq_len, "replay_buffer.size", rb.size,
          "must hold at least batch_size * seq_len transitions")
    need(rb.size >= c.num_envs * rb.seq_len, "replay_buffer.size", rb.size,
          f"each of the collector.num_envs={c.num_envs} env rows must hold replay_buffer.seq_len={rb.seq_len} "
          f"steps: at least {c.num_envs * rb.seq_len}")
    need(c.total_frames >= c.num_envs * rb.seq_len, "collector.total_frames", c.total_frames,
          f"no env would reach replay_buffer.seq_len={rb.seq_len} steps: at least num_envs * seq_len = "
          f"{c.num_envs * rb.seq_len}")
    number(cfg, "optim.lr", 0.0, 1.0, open_low=True)
    number(cfg, "optim.model_lr", 0.0, 1.0, open_low=True)
    number(cfg, "optim.agc", 0.0)
    need(isinstance(cfg.optim.foreach, bool), "optim.foreach", cfg.optim.foreach, "valid choices: true, false")
    need(isinstance(cfg.optim.compile, bool) or cfg.optim.compile in REGIONAL_COMPILE, "optim.compile",
         cfg.optim.compile, f"valid choices: false, true, {', '.join(REGIONAL_COMPILE)}")
    number(cfg, "optim.train_ratio", 0.0, open_low=True)
    number(cfg, "loss.gamma", 0.0, 1.0, open_low=True)
    number(cfg, "loss.lmbda", 0.0, 1.0)
    number(cfg, "loss.free_bits", 0.0)
    number(cfg, "loss.entropy_bonus", 0.0)
    number(cfg, "loss.replay_value_loss_weight", 0.0)
    number(cfg, "loss.slow_critic_tau", 0.0, 1.0, open_low=True)
    number(cfg, "networks.policy_min_std", 0.0, open_low=True)
    need(cfg.networks.policy_max_std > cfg.networks.policy_min_std, "networks.policy_max_std",
          cfg.networks.policy_max_std, "must exceed networks.policy_min_std")
    backends = ("wandb", "tensorboard", "csv", "none")
    need(cfg.logger.backend in backends, "logger.backend", cfg.logger.backend, f"valid choices: {', '.join(backends)}")
    need(cfg.logger.wandb_mode in ("offline", "online"), "logger.wandb_mode", cfg.logger.wandb_mode,
          "valid choices: offline, online")
    try:
        out = cfg.eval.out
    except Exception:  # noqa: BLE001 - an interpolation such as ${hydra:runtime.output_dir}: checked inside the run
        out = None
    if out is not None:
        check_writable_file(str(out))
    if cfg.resume is not None:
        if not Path(str(cfg.resume)).exists():
            raise ConfigError(f"resume={str(cfg.resume)!r}: no such checkpoint folder")


COLLECTOR_BACKENDS = ("local", "ray")


def distributed_collection(cfg: DictConfig) -> bool:
    """Whether the recipe collects in worker processes (``collector.workers > 1`` or ``collector.backend=ray``)
    rather than with one ``Collector`` in the learner's process (the default)."""
    return cfg.collector.workers > 1 or cfg.collector.backend == "ray"


def validate_collector(cfg: DictConfig) -> None:
    """Check ``collector.workers``, ``backend``, ``sync``, ``ray_address`` and ``compile_policy``; raise
    :class:`ConfigError`."""
    c = cfg.collector
    positive_int(cfg, "collector.workers")
    need(c.num_envs % c.workers == 0, "collector.workers", c.workers,
         f"each worker steps collector.num_envs / workers envs: it must divide collector.num_envs={c.num_envs}")
    need(c.backend in COLLECTOR_BACKENDS, "collector.backend", c.backend,
         f"valid choices: {', '.join(COLLECTOR_BACKENDS)}")
    need(isinstance(c.sync, bool), "collector.sync", c.sync, "valid choices: true, false")
    compile_policy = OmegaConf.select(cfg, "collector.compile_policy", default=False)
    need(isinstance(compile_policy, bool), "collector.compile_policy", compile_policy, "valid choices: true, false")
    if not c.sync:
        # An async collector hands over one worker's [num_envs / workers, time] batch at a time, in arrival
        # order; the replay storage is one [env row, time] ring with a single time cursor, so each batch would
        # be written after another worker's in the same rows and every trajectory cut at every batch boundary.
        raise ConfigError("collector.sync=false is not supported: an async collector yields one worker's batch "
                          "at a time, and the [num_envs, time] replay storage would interleave the workers' "
                          "batches along time, cutting every trajectory at each batch (no sequence could span "
                          "two batches); valid choices: true")
    if c.ray_address is not None:
        need(isinstance(c.ray_address, str) and c.ray_address.strip() != "", "collector.ray_address",
             c.ray_address, "null (start a local Ray cluster) or a Ray address (auto, host:port, ray://host:port)")
        need(c.backend == "ray", "collector.ray_address", c.ray_address, "applies to collector.backend=ray only")
    if c.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ConfigError("collector.backend=ray needs the package ray: pip install -e '.[scale]'") from None
    if distributed_collection(cfg) and OmegaConf.select(cfg, "env.parallel", default=False):
        raise ConfigError("env.parallel=true with collector.workers > 1 or collector.backend=ray: the workers "
                          "already run in processes of their own; use one or the other")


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


_COMMON_ENV_KEYS = {"name", "task", "spec", "from_pixels", "action_repeat", "max_episode_steps", "parallel", "batched",
                    "render", "distractors", "task_descriptor"}
_TEXT_ENCODERS: dict = {}


def _distractors(cfg: DictConfig, seed: int) -> list:
    d = cfg.env.distractors
    if d.random_walks + d.oscillators + d.controllable == 0:
        return []
    obs_key = keys.PIXELS if cfg.env.get("from_pixels") or (cfg.env.name == "factored" and cfg.env.spec is None
                                                              and cfg.env.task == "pixels") else keys.OBSERVATION
    return [DistractorTransform(random_walks=d.random_walks, oscillators=d.oscillators, controllable=d.controllable,
                                mode=d.mode, obs_key=obs_key, seed=seed)]


def build_env(cfg: DictConfig, *, num_envs: int, seed: int, parts=None):
    """The suite's batched env (``make_env``) with the configured distractors, descriptor and primer."""
    transforms = _distractors(cfg, seed)
    if cfg.env.name == "factored":
        env = make_env("factored", task=cfg.env.task, spec=cfg.env.spec, num_envs=num_envs, seed=seed,
                       transforms=transforms)
    else:
        e = cfg.env
        render = OmegaConf.to_container(e.render)
        suite_kwargs = {k: v for k, v in OmegaConf.to_container(e).items() if k not in _COMMON_ENV_KEYS}
        env = make_env(e.name, task=e.task, num_envs=num_envs, seed=seed, from_pixels=e.from_pixels,
                       action_repeat=e.action_repeat, render=render, max_episode_steps=e.max_episode_steps,
                       parallel=e.parallel, batched=e.get("batched", False) and not e.parallel,
                       suite_kwargs=suite_kwargs,
                       transforms=transforms)
        if e.task_descriptor != "none":
            from mist_torchrl.text import TaskDescriptor, make_text_encoder

            if e.task_descriptor not in _TEXT_ENCODERS:
                _TEXT_ENCODERS[e.task_descriptor] = make_text_encoder(e.task_descriptor)
            descriptor = _TEXT_ENCODERS[e.task_descriptor].encode([env.suite_info.instruction])[0]
            env.append_transform(TaskDescriptor(descriptor))
    if parts is not None:
        add_recurrent_primer(env, state_dim=parts.state_dim, belief_dim=parts.belief_dim)
    return env


LATENTS = ("split", "stock")


def split_task_blocks(cfg: DictConfig) -> int:
    """Blocks of the task part with ``mist.latent=split`` (0: TorchRL's RSSM as is)."""
    if not cfg.mist.enabled or cfg.mist.latent != "split":
        return 0
    return int(round(cfg.mist.task_fraction * cfg.networks.num_blocks))


def task_descriptor_in_use(cfg: DictConfig) -> bool:
    """Whether MINE's task descriptor g is the env's encoded instruction (else: the reward, the paper's fallback)."""
    has_task = OmegaConf.select(cfg, "env.task_descriptor", default="none") not in (None, "none")
    return cfg.mist.descriptor == "task" or (cfg.mist.descriptor == "auto" and has_task)


def structure_spec(cfg: DictConfig, env) -> tuple[dict | None, dict | None]:
    """Keyword arguments of ``MistStructure`` and ``MistStructureLoss`` when ``mist.enabled``, else ``(None, None)``."""
    if not cfg.mist.enabled:
        return None, None
    n, m = cfg.networks, cfg.mist
    use_task = task_descriptor_in_use(cfg)
    blocks = latent_blocks(state_dim=n.num_categoricals * n.num_classes, belief_dim=n.rnn_hidden_dim,
                           num_blocks=n.num_blocks)
    structure = dict(
        task_dim=int(env.observation_spec[keys.TASK].shape[-1]) if use_task else 0,
        state_dim=n.num_categoricals * n.num_classes,
        belief_dim=n.rnn_hidden_dim,
        action_dim=int(env.action_spec.shape[-1]),
        cover=m.cover,
        use_mask=m.mask,
        hidden_dim=n.hidden_dim,
        mine_hidden=m.mine_hidden,
        gate=m.gate,
        masked_dynamics=m.sufficiency_horizon > 1,
        groups=blocks if m.gate == "block" else None,
        projected=m.projected,
        projection_init=m.projection_init,
        units=m.units,
        units_horizon=m.units_horizon,
        closed=(blocks >= split_task_blocks(cfg)) if m.reads == "task" else None,
    )
    loss = dict(
        use_task=use_task,
        lambda_sufficiency=m.sufficiency,
        mi_weight_end=m.mi_weight,
        sparsity_end=m.sparsity,
        schedule_start=m.schedule_start,
        schedule_end=m.schedule_end,
        sufficiency_horizon=m.sufficiency_horizon,
        projection_decay=m.projection_decay if m.projected else 0.0,
        rate_weight=m.rate,
        units_weight=m.units_weight,
    )
    return structure, loss


def agent_spec(cfg: DictConfig, env) -> dict:
    """The agent spec (``mist_torchrl.agent``) of this config on ``env``: what checkpoints store."""
    obs_key = env.suite_info.obs_key
    n = cfg.networks
    action_dim = int(env.action_spec.shape[-1])
    low, high = (b.reshape(-1, action_dim)[0].clone().cpu() for b in (env.action_spec.space.low,
                                                                      env.action_spec.space.high))
    structure, structure_loss = structure_spec(cfg, env)
    dreamer = dict(
        imagination_reward=cfg.mist.imagination_reward,
        obs_key=obs_key,
        obs_shape=list(env.observation_spec[obs_key].shape[1:]),
        hidden_dim=n.hidden_dim,
        rnn_hidden_dim=n.rnn_hidden_dim,
        num_categoricals=n.num_categoricals,
        num_classes=n.num_classes,
        obs_embed_dim=n.obs_embed_dim,
        mlp_layers=n.mlp_layers,
        num_blocks=n.num_blocks,
        independent_blocks=n.independent_blocks,
        task_blocks=split_task_blocks(cfg),
        decoder_task_grad=cfg.mist.decoder_task_grad,
        task_kl_weight=cfg.mist.task_kl,
        world_model_heads=cfg.mist.world_model_heads,
        cnn_depth=n.cnn_depth,
        policy_min_std=n.policy_min_std,
        policy_max_std=n.policy_max_std,
        imagination_horizon=cfg.loss.imagination_horizon,
        gamma=cfg.loss.gamma,
        lmbda=cfg.loss.lmbda,
        free_bits=cfg.loss.free_bits,
        entropy_bonus=cfg.loss.entropy_bonus,
        replay_value_loss_weight=cfg.loss.replay_value_loss_weight,
        slow_critic_tau=cfg.loss.slow_critic_tau,
    )
    return {"dreamer": dreamer, "action_low": low, "action_high": high, "structure": structure,
            "structure_loss": structure_loss}


def build_agent(cfg: DictConfig, env, device: torch.device):
    return make_agent(agent_spec(cfg, env), device=device)


def plain_world_model_config(cfg: DictConfig) -> DictConfig:
    """The subset of ``mist_dreamer``'s config that :func:`build_agent` reads, for a plain DreamerV3 world model
    (MIST off) of ``cfg.networks`` / ``cfg.loss``: the probing table's world model, and an explorer's with
    ``skills.input=latent``."""
    return OmegaConf.create({
        "networks": OmegaConf.to_container(cfg.networks), "loss": OmegaConf.to_container(cfg.loss),
        "mist": {"enabled": False, "latent": "stock", "imagination_reward": "world_model",
                 "decoder_task_grad": True, "task_kl": 0.0, "world_model_heads": "task"},
    })


SKILL_INPUTS = ("observation", "latent")
"""What the explorers' networks read (``skills.input``): the raw observation, or a world model's latent."""


def explorer_latent(cfg: DictConfig, env, device: torch.device, *, updates_per_frame: float, batch_size: int,
                    seq_len: int, model_lr: float, size: int):
    """The world model an explorer reads with ``skills.input=latent``
    (:class:`~mist_torchrl.exploration.latent.LatentWorldModel`): its own plain DreamerV3 instance of
    ``cfg.networks`` / ``cfg.loss`` (initialised from the global RNG), trained on the batches the explorer trains
    on, ``updates_per_frame`` updates per env step."""
    from mist_torchrl.exploration.latent import LatentWorldModel

    parts = build_agent(plain_world_model_config(cfg), env, device)
    return LatentWorldModel(parts, updates_per_frame=updates_per_frame, batch_size=batch_size, seq_len=seq_len,
                            model_lr=model_lr, size=size, device=device)


#: optim.compile values that compile parts of the learner and leave the step eager (compile_regions).
REGIONAL_COMPILE = ("networks", "world_model", "losses")


def compile_regions(mode, loss) -> list[str]:
    """Compile ``loss`` in place as ``optim.compile=<mode>`` asks, for ``mode`` in :data:`REGIONAL_COMPILE`
    (:func:`~mist_torchrl.training.compile_networks`); ``false`` / ``true`` compile nothing here (``true`` is the
    stepper's ``compile_train_step``). Returns the modules compiled."""
    if mode not in REGIONAL_COMPILE:
        return []
    return compile_networks(loss, world_model=mode == "world_model", losses=mode == "losses")


def build_optimizer(cfg: DictConfig, parts, optimizer_class=None) -> torch.optim.Optimizer:
    """The learner's DreamerV3 optimizer over ``parts.loss``: the world model at ``optim.model_lr``, the
    structure (mask, masked reward head, MINE) at ``mist.lr``, the rest (actor, value) at ``optim.lr``.
    ``optimizer_class``: default :class:`~mist_torchrl.optim.ForeachDreamerV3Optimizer` when
    ``optim.foreach``, else TorchRL's ``DreamerV3Optimizer`` (same update, same state dict)."""
    model_params = list(parts.loss.model_loss.parameters())
    structure_params = list(parts.structure.parameters()) if parts.structure is not None else []
    taken = {id(p) for p in model_params + structure_params}
    groups = [
        {"params": model_params, "lr": cfg.optim.model_lr},
        {"params": [p for p in parts.loss.parameters() if id(p) not in taken], "lr": cfg.optim.lr},
    ]
    if structure_params:
        groups.append({"params": structure_params, "lr": cfg.mist.lr})
    if optimizer_class is None:
        optimizer_class = ForeachDreamerV3Optimizer if cfg.optim.foreach else DreamerV3Optimizer
    return optimizer_class(groups, lr=cfg.optim.lr, agc=cfg.optim.agc, warmup_steps=cfg.optim.warmup_steps)


def build_replay_buffer(cfg: DictConfig, *, obs_key: str | None = None, episode_length: int | None = None,
                        run_dir: Path | None = None) -> ReplayBuffer:
    """The ``[num_envs, time]`` sequence buffer; pixel frames stored once (``replay_buffer.pixels_once``, when
    ``obs_key`` is ``"pixels"``), in memmap files under ``<run_dir>/replay_memmap`` (``replay_buffer.memmap``)."""
    rb = cfg.replay_buffer
    memmap = rb.get("memmap", False)
    if memmap and run_dir is None:
        raise ValueError("replay_buffer.memmap=true needs the run folder (run_dir) to write its files in")
    shared = keys.PIXELS if rb.get("pixels_once", False) and obs_key == keys.PIXELS else None
    return sequence_replay_buffer(size=rb.size, batch_size=rb.batch_size, seq_len=rb.seq_len, shared_obs_key=shared,
                                  episode_length=episode_length,
                                  memmap_dir=Path(run_dir) / "replay_memmap" if memmap else None)


class WorkerEnv:
    """Picklable constructor of one collector worker's env: :func:`build_env` with ``num_envs`` envs from
    ``seed`` (env ``i`` gets ``seed + i``) and the policy's recurrent-state primer (``state_dim`` /
    ``belief_dim``). Each worker of a ``MultiSyncCollector`` or a ``RayCollector`` calls it in its own
    process, so no env crosses a process boundary."""

    def __init__(self, cfg: DictConfig, *, num_envs: int, seed: int, state_dim: int, belief_dim: int):
        self.cfg, self.num_envs, self.seed = cfg, num_envs, seed
        self.state_dim, self.belief_dim = state_dim, belief_dim

    def __call__(self):
        from types import SimpleNamespace

        # Called in the worker's own process: seed its torch RNG (the policy's exploration noise). A spawned
        # worker starts from torch's default seed, so without this every worker would draw the same noise.
        torch.manual_seed(self.seed)
        dims = SimpleNamespace(state_dim=self.state_dim, belief_dim=self.belief_dim)
        return build_env(self.cfg, num_envs=self.num_envs, seed=self.seed, parts=dims)


def worker_envs(cfg: DictConfig, *, seed: int, state_dim: int, belief_dim: int) -> list[WorkerEnv]:
    """One :class:`WorkerEnv` per ``collector.workers``; worker ``w`` steps envs ``w * k .. (w + 1) * k - 1``
    of the single-process run (``k = num_envs / workers``, same seeds)."""
    k = cfg.collector.num_envs // cfg.collector.workers
    return [WorkerEnv(cfg, num_envs=k, seed=seed + w * k, state_dim=state_dim, belief_dim=belief_dim)
            for w in range(cfg.collector.workers)]


def merge_worker_rows(data):
    """A ``RayCollector`` batch ``[workers, k, time]`` as ``[workers * k, time]`` env rows (what the replay
    storage takes). Each remote collector numbers its trajectories from 0, so worker ``w``'s id ``i``
    becomes ``i * workers + w``: unique across workers, increasing within each."""
    workers = data.shape[0]
    traj = data.get(("collector", "traj_ids"))
    offset = torch.arange(workers, device=traj.device).view(workers, *([1] * (traj.ndim - 1)))
    data.set(("collector", "traj_ids"), traj * workers + offset)
    if any(name is not None for name in data.names):  # the remote batches carry a "time" dim name
        data = data.rename(*([None] * data.batch_dims))
    return data.reshape(-1, *data.shape[2:])


def build_collector(cfg: DictConfig, env, policy, device: torch.device, *, frames_done: int, parts=None):
    """The recipe's collector over ``policy``.

    ``collector.workers=1``, ``backend=local`` (the default): one TorchRL ``Collector`` over ``env`` in this
    process. Otherwise (``parts``: the agent, for the recurrent-state sizes; ``env`` is unused):
    ``collector.workers`` processes, each building its own env of ``num_envs / workers`` envs
    (:class:`WorkerEnv`): TorchRL's ``MultiSyncCollector`` (``backend=local``, batches concatenated along the
    env dim) or ``RayCollector`` (``backend=ray``; a local Ray cluster is started when
    ``collector.ray_address`` is null). Either yields ``[num_envs, time]`` batches with unique trajectory ids
    and syncs ``policy``'s weights (the MIST mask, a registered submodule of the actor, included) to every
    worker before each batch, so each batch is collected with the weights of the updates before it.
    A resumed run (``frames_done > 0``) re-seeds the workers' envs with ``seed + frames_done``.
    """
    c = cfg.collector
    remaining = c.total_frames - frames_done
    common = dict(
        frames_per_batch=c.frames_per_batch,
        total_frames=max(remaining, c.frames_per_batch),
        init_random_frames=max(0, c.init_random_frames - frames_done),
        exploration_type=ExplorationType.RANDOM,
    )
    # TorchRL compiles the policy at its first call (torch.compile, inductor); on Ray, in each remote collector
    compile_policy = OmegaConf.select(cfg, "collector.compile_policy", default=False)
    compiled = {"compile_policy": True} if compile_policy else {}
    if not distributed_collection(cfg):
        return Collector(env, policy, policy_device=device, env_device="cpu", storing_device="cpu", **common,
                         **compiled)
    seed = cfg.seed + frames_done if frames_done else cfg.seed
    env_fns = worker_envs(cfg, seed=seed, state_dim=parts.state_dim, belief_dim=parts.belief_dim)
    if c.backend == "local":
        from torchrl.collectors import MultiSyncCollector

        return MultiSyncCollector(env_fns, policy, policy_device=device, env_device="cpu", storing_device="cpu",
                                  cat_results=0, update_at_each_batch=True, use_buffers=True, **common, **compiled)
    import ray.cloudpickle
    from torchrl.collectors.distributed import RayCollector

    # The env constructors live in this recipe module, which a Ray worker cannot import (it is not a package):
    # pickle it by value so that a worker needs only the installed package, on any node.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray_init = {"address": c.ray_address, "ignore_reinit_error": True}
    if c.ray_address is None:
        # A local cluster with a CPU slot per worker on any machine. Worker logs stay in Ray's log folder (each
        # remote collector prints its whole policy at start); a worker's error still reaches this process.
        ray_init.update(num_cpus=max(c.workers, os.cpu_count() or 1), include_dashboard=False, log_to_driver=False)
    collector = RayCollector(env_fns, policy, sync=True, update_after_each_batch=True, postproc=merge_worker_rows,
                             **({"collector_kwargs": compiled} if compiled else {}),
                             ray_init_config=ray_init, remote_configs={"num_cpus": 1, "num_gpus": 0},
                             policy_device="cpu", env_device="cpu", storing_device="cpu", **common)
    collector.update_policy_weights_()  # the first sync (RayWeightSyncScheme connects lazily)
    return collector


def build_logger(cfg: DictConfig, run_dir: Path, state_dict=None):
    if cfg.logger.backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    exp_name = cfg.logger.exp_name or f"{cfg.env.name}-{cfg.env.task}-seed{cfg.seed}"
    kwargs = {}
    if cfg.logger.backend == "wandb":
        os.environ.setdefault("WANDB_SILENT", "true")
        kwargs["wandb_kwargs"] = {"mode": cfg.logger.wandb_mode, "project": cfg.logger.project, "dir": str(run_dir)}
    return get_logger(cfg.logger.backend, str(run_dir / "logs"), exp_name, state_dict=state_dict, **kwargs)


def resolve_checkpoint(path: str | Path) -> Path:
    try:
        return _resolve_checkpoint(path)
    except FileNotFoundError as err:
        raise ConfigError(f"resume={str(path)!r}: {err}") from None
