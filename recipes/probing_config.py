"""The probing table's configuration (``recipes/config/probing``): its checks, with one-line :class:`ConfigError`
messages naming the key, and the ``auto`` values resolved from the scene (``recipes/probing_table.py`` runs it)."""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig, ListConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))

from config_checks import ConfigError, check_writable_file, need, number, positive_int
from dreamer_config import validate_env
from exploration_config import SKILL_INPUTS

from mist_torchrl import exploration
from mist_torchrl.envs import FactoredPOMDPEnv, load_spec
from mist_torchrl.exploration.table import ProbingScene


def scene(cfg: DictConfig) -> ProbingScene:
    """The scene of ``cfg.env``: a factored spec, or the RoboSuite probing scene (``spec=None``)."""
    if cfg.env.name == "robosuite":
        from mist_torchrl.envs.robosuite import PROBE_CONTROLLABLE, PROBE_FACTOR_NAMES

        e = cfg.env
        length = -(-e.horizon // e.action_repeat)
        if e.max_episode_steps is not None:
            length = min(length, e.max_episode_steps)
        hidden = tuple(n for n in PROBE_FACTOR_NAMES if n.endswith(("_mass", "_friction")))
        return ProbingScene("robosuite/probe", PROBE_FACTOR_NAMES, hidden, PROBE_CONTROLLABLE, length)
    spec = load_spec(str(cfg.env.spec) if cfg.env.spec is not None else cfg.env.task)
    return ProbingScene(f"factored/{spec.name}", tuple(spec.factor_names), tuple(spec.hidden_factors),
                        exploration.controllable_factors(spec), spec.episode_length, spec)


def probe_factors(cfg: DictConfig, spec: ProbingScene) -> list[str]:
    """The factors mist intervenes on to score skills: ``all``, ``hidden`` (the spec's hidden factors, what a
    probing scaffold is built to show) or a list. On the RoboSuite scene the interventions are the scene's
    variants that change these factors (hidden: mass and friction; all: the rotations too)."""
    return exploration.choose_factors(cfg.mist.factors, spec)


def mist_lengths(cfg: DictConfig, spec: ProbingScene) -> dict[str, int | None]:
    """``mist.rollout_length`` and ``mist.segment_window`` with ``auto`` resolved from the spec
    (:func:`~mist_torchrl.exploration.resolve_mist_lengths`: the reveal horizon of ``mist.factors``, the
    fewest steps under a constant action until they show; on the RoboSuite scene, which has no noise-free model
    for it, the whole episode); ``segment_window: null`` is the whole rollout. Also ``reveal_horizon``."""
    m = cfg.mist
    env = FactoredPOMDPEnv(spec.spec, num_envs=1) if spec.spec is not None else None
    return exploration.resolve_mist_lengths(env, factors=probe_factors(cfg, spec), segment_length=m.segment_length,
                                            rollout_length=m.rollout_length, segment_window=m.segment_window,
                                            episode_length=spec.episode_length)


def observation_norm(cfg: DictConfig) -> bool:
    """``obs_norm.enabled`` with ``auto`` resolved: on for the RoboSuite scene, off for factored specs."""
    enabled = cfg.obs_norm.enabled
    return cfg.env.name == "robosuite" if enabled == "auto" else bool(enabled)


def probe_init(cfg: DictConfig) -> str:
    """``probe.init`` with ``auto`` resolved: ``uniform`` (every factor on [-1, 1]) on a factored spec, ``env`` (the
    scene's own draw of a variant) on the RoboSuite scene."""
    if cfg.probe.init != "auto":
        return cfg.probe.init
    return "env" if cfg.env.name == "robosuite" else "uniform"


def scoring_encoder(cfg: DictConfig) -> str:
    """``mist.scoring_encoder`` with ``auto`` resolved (:func:`~mist_torchrl.exploration.resolve_scoring_encoder`:
    the library's encoder when it has one, separability > 0, and the scoring is joint)."""
    m = cfg.mist
    return exploration.resolve_scoring_encoder(m.scoring_encoder, scoring=m.scoring,
                                               separability_weight=m.separability_weight)


def scoring_split(cfg: DictConfig) -> str:
    """``mist.scoring_split`` with ``auto`` resolved (:func:`~mist_torchrl.exploration.resolve_scoring_split`:
    ``heldout`` where the scoring is joint and ``budget.num_envs`` a multiple of 4, at least 8)."""
    return exploration.resolve_scoring_split(cfg.mist.scoring_split, scoring=cfg.mist.scoring,
                                             num_envs=cfg.budget.num_envs)


def budget_split(cfg: DictConfig, spec: ProbingScene) -> dict[str, int]:
    """Env steps of mist's phases: ``library`` (skill training), ``scoring`` (intervention rollouts) and
    ``probing`` (the kept skills), summing to ``budget.frames``."""
    b, m = cfg.budget, cfg.mist
    scoring = exploration.scoring_frames(m.scoring, candidates=m.candidates, factors=len(probe_factors(cfg, spec)),
                                         num_envs=b.num_envs, rollout_length=mist_lengths(cfg, spec)["rollout_length"])
    return exploration.mist_phase_frames(b.frames, frames_per_batch=b.frames_per_batch,
                                         probing_fraction=m.probing_fraction, scoring=scoring)


def validate_probing_config(cfg: DictConfig) -> None:
    """Check every value the probing recipe reads; raise :class:`ConfigError` on the first bad one."""
    _validate_sizes(cfg)
    _validate_scene(cfg, scene(cfg))


def _validate_sizes(cfg: DictConfig) -> None:
    """The env, the methods and every count, rate and budget multiple (before the scene is read)."""
    validate_env(cfg)
    need(cfg.env.name in ("factored", "robosuite"), "env", cfg.env.name,
         "valid choices: factored, robosuite (env.task=probe): the envs that take interventions")
    if cfg.env.name == "robosuite":
        from mist_torchrl.envs.robosuite import canonical_robosuite_task

        need(canonical_robosuite_task(cfg.env.task) == "probe", "env.task", cfg.env.task,
             "valid choices for env=robosuite: probe (the probing scene and its variants)")
        need(not cfg.env.parallel, "env.parallel", cfg.env.parallel,
             "must be false: the scene's interventions reach simulators in this process (ProbeSceneEnv)")
        need(not cfg.env.from_pixels, "env.from_pixels", cfg.env.from_pixels,
             "must be false: the skill networks read the state observation")
        need(cfg.env.probe_variant is None, "env.probe_variant", cfg.env.probe_variant,
             "must be null: the probes need every variant, and mist's interventions set them")
        need(cfg.probe.init in ("auto", "env"), "probe.init", cfg.probe.init,
             "auto or env on the RoboSuite scene (each reset draws a variant); uniform is for factored specs")
        if "mist" in cfg.methods:
            need(cfg.mist.scoring == "joint", "mist.scoring", cfg.mist.scoring,
                 "must be joint on the RoboSuite scene (per_factor sweeps one factor's range, which it has not)")
    methods = cfg.methods
    need(isinstance(methods, ListConfig) and len(methods) > 0, "methods", methods,
         f"a non-empty list of {', '.join(exploration.METHODS)}")
    for m in methods:
        need(m in exploration.METHODS, "methods", m, f"unknown method; valid choices: {', '.join(exploration.METHODS)}")
    need(len(set(methods)) == len(methods), "methods", list(methods), "each method at most once")
    if "curious_replay" in methods:  # not after the other methods' training: TorchRL's extension must load
        from mist_torchrl.exploration.curious_replay import require_segment_trees

        require_segment_trees()
    need(isinstance(cfg.progress, bool), "progress", cfg.progress, "valid choices: true, false")
    for key in ("budget.frames", "budget.num_envs", "budget.frames_per_batch", "skills.dim", "skills.num_cells",
                "skills.depth", "skills.batch_size", "skills.buffer_size", "mist.candidates", "mist.keep",
                "mist.segment_length", "mist.encoder_dim", "mist.encoder_hidden",
                "mist.encoder_updates", "world_model.updates", "world_model.batch_size", "world_model.seq_len",
                "probe.episodes", "probe.steps", "probe.fit_steps", "coverage.episodes", "plan2explore.hidden"):
        positive_int(cfg, key)
    for key in ("networks.hidden_dim", "networks.rnn_hidden_dim", "networks.num_categoricals", "networks.num_classes",
                "networks.obs_embed_dim", "networks.mlp_layers", "networks.num_blocks", "networks.cnn_depth",
                "loss.imagination_horizon"):
        positive_int(cfg, key)
    positive_int(cfg, "skills.dim", minimum=2)
    positive_int(cfg, "plan2explore.members", minimum=2)
    positive_int(cfg, "plan2explore.depth", minimum=0)
    number(cfg, "curious_replay.alpha", 0.0, open_low=True)
    number(cfg, "curious_replay.count_bonus", 0.0)
    number(cfg, "curious_replay.count_decay", 0.0, 1.0)
    positive_int(cfg, "probe.episodes", minimum=4)
    if cfg.probe.envs is not None:
        positive_int(cfg, "probe.envs", minimum=2)
        need(cfg.probe.episodes % cfg.probe.envs == 0, "probe.envs", cfg.probe.envs,
             f"must divide probe.episodes={cfg.probe.episodes} (the probe rolls probe.envs simulators out in rounds)")
    if cfg.skills.every is not None:
        positive_int(cfg, "skills.every")
    for key in ("skills.lr", "mist.encoder_lr", "world_model.model_lr"):
        number(cfg, key, 0.0, 1.0, open_low=True)
    number(cfg, "skills.gamma", 0.0, 1.0, open_low=True)
    number(cfg, "skills.tau", 0.0, 1.0, open_low=True)
    number(cfg, "skills.alpha_init", 0.0, open_low=True)
    number(cfg, "skills.utd_ratio", 0.0, open_low=True)
    need(cfg.skills.input in SKILL_INPUTS, "skills.input", cfg.skills.input, f"valid choices: {', '.join(SKILL_INPUTS)}")
    number(cfg, "skills.latent_updates_per_frame", 0.0, open_low=True)
    b = cfg.budget
    need(b.frames_per_batch % b.num_envs == 0, "budget.frames_per_batch", b.frames_per_batch,
         f"must be a multiple of budget.num_envs={b.num_envs}")
    need(b.frames % b.frames_per_batch == 0, "budget.frames", b.frames,
         f"must be a multiple of budget.frames_per_batch={b.frames_per_batch}")


def _validate_scene(cfg: DictConfig, spec: ProbingScene) -> None:
    """What depends on the scene: lengths against its episodes, its factors, mist's options and its budget."""
    b, methods = cfg.budget, cfg.methods
    seq_len = cfg.world_model.seq_len
    need(seq_len <= spec.episode_length, "world_model.seq_len", seq_len,
         f"longer than an episode of {spec.name}: valid 1..{spec.episode_length}")
    need(b.frames >= b.num_envs * seq_len, "budget.frames", b.frames,
         f"no env row would reach world_model.seq_len={seq_len} steps: at least {b.num_envs * seq_len}")
    need(cfg.probe.steps <= spec.episode_length, "probe.steps", cfg.probe.steps,
         f"valid 1..{spec.episode_length} (one episode of {spec.name})")
    need(cfg.obs_norm.enabled in ("auto", True, False), "obs_norm.enabled", cfg.obs_norm.enabled,
         "valid choices: auto, true, false")
    positive_int(cfg, "obs_norm.episodes", minimum=2)
    need(cfg.probe.init in ("auto", *exploration.PROBE_INITS), "probe.init", cfg.probe.init,
         f"valid choices: auto, {', '.join(exploration.PROBE_INITS)}")
    need(cfg.mist.library in exploration.SKILL_LIBRARIES, "mist.library", cfg.mist.library,
         f"valid choices: {', '.join(exploration.SKILL_LIBRARIES)}")
    number(cfg, "mist.probing_fraction", 0.0, 1.0, open_low=True)
    number(cfg, "mist.separability_weight", 0.0)
    need(cfg.mist.segment_at in exploration.SEGMENT_AT, "mist.segment_at", cfg.mist.segment_at,
         f"valid choices: {', '.join(exploration.SEGMENT_AT)}")
    if cfg.mist.rollout_length != "auto":
        need(isinstance(cfg.mist.rollout_length, int) and not isinstance(cfg.mist.rollout_length, bool)
             and cfg.mist.rollout_length >= 1, "mist.rollout_length", cfg.mist.rollout_length,
             "auto (from the spec's reveal horizon) or an integer >= 1")
    window = cfg.mist.segment_window
    if window not in ("auto", None):
        need(isinstance(window, int) and not isinstance(window, bool) and window >= cfg.mist.segment_length,
             "mist.segment_window", window,
             f"auto, null (the whole rollout) or an integer >= mist.segment_length={cfg.mist.segment_length}")
    need(cfg.mist.scoring in exploration.SCORINGS, "mist.scoring", cfg.mist.scoring,
         f"valid choices: {', '.join(exploration.SCORINGS)}")
    need(cfg.mist.scoring_encoder in ("auto", *exploration.SCORING_ENCODERS), "mist.scoring_encoder",
         cfg.mist.scoring_encoder, f"valid choices: auto, {', '.join(exploration.SCORING_ENCODERS)}")
    need(cfg.mist.scoring_split in ("auto", *exploration.SCORING_SPLITS), "mist.scoring_split", cfg.mist.scoring_split,
         f"valid choices: auto, {', '.join(exploration.SCORING_SPLITS)}")
    if cfg.mist.scoring_split == "heldout":
        need(cfg.mist.scoring == "joint", "mist.scoring_split", "heldout", "needs mist.scoring=joint")
        need(exploration.heldout_envs_ok(cfg.budget.num_envs), "budget.num_envs", cfg.budget.num_envs,
             "mist.scoring_split=heldout needs a multiple of 4, at least 8 (two paired rollout sets per candidate)")
    if cfg.mist.scoring_encoder == "library":
        need(cfg.mist.separability_weight > 0 and cfg.mist.scoring == "joint", "mist.scoring_encoder", "library",
             "needs mist.separability_weight > 0 (the library's encoder) and mist.scoring=joint (its segments)")
    factors = cfg.mist.factors
    if factors == "hidden":
        need(len(spec.hidden_factors) > 0, "mist.factors", factors,
             f"{spec.name} has no hidden factors (observed: false); use all or a list of "
             f"{', '.join(spec.factor_names)}")
    elif factors != "all":
        need(isinstance(factors, ListConfig) and len(factors) > 0, "mist.factors", factors,
             f"all, hidden, or a list of factors of {spec.name}: {', '.join(spec.factor_names)}")
        for f in factors:
            need(f in spec.factor_names, "mist.factors", f,
                 f"unknown factor; valid factors of {spec.name}: {', '.join(spec.factor_names)}")
    if spec.spec is None:
        from mist_torchrl.envs.robosuite import variant_indices

        try:
            variant_indices(probe_factors(cfg, spec))
        except ValueError as err:
            need(False, "mist.factors", factors, str(err))
    if "mist" in methods:
        m = cfg.mist
        need(b.num_envs >= 4 and b.num_envs % 2 == 0, "budget.num_envs", b.num_envs,
             "mist needs an even number >= 4 (two intervention rollouts at each of num_envs / 2 values)")
        need(m.keep <= m.candidates, "mist.keep", m.keep, f"at most mist.candidates={m.candidates}")
        lengths = mist_lengths(cfg, spec)
        need(m.segment_length <= lengths["rollout_length"], "mist.segment_length", m.segment_length,
             f"at most mist.rollout_length={lengths['rollout_length']}")
        need(lengths["rollout_length"] <= spec.episode_length, "mist.rollout_length", m.rollout_length,
             f"valid 1..{spec.episode_length}")
        need(lengths["segment_window"] is None or lengths["segment_window"] <= lengths["rollout_length"],
             "mist.segment_window", m.segment_window, f"at most mist.rollout_length={lengths['rollout_length']}")
        split = budget_split(cfg, spec)
        need(split["library"] > 0, "mist.probing_fraction", m.probing_fraction,
             f"leaves no batch of budget.frames_per_batch={b.frames_per_batch} for the skill library")
        per_factor = m.scoring == "per_factor"
        need(split["probing"] >= 0, "mist.candidates", m.candidates,
             f"the scoring rollouts (candidates x {'factors x ' if per_factor else ''}num_envs x rollout_length = "
             f"{split['scoring']} steps) exceed the probing phase ({split['scoring'] + split['probing']} of "
             f"budget.frames={b.frames}); lower mist.candidates / mist.rollout_length"
             f"{', use mist.scoring=joint' if per_factor else ''} or raise mist.probing_fraction")
    if cfg.out is not None:
        try:
            check_writable_file(str(cfg.out))
        except ConfigError as err:
            raise ConfigError(str(err).replace("eval.out=", "out=")) from None
