"""The paper's probing table (tab:representation): which exploration data lets the same world model
recover the factors best, at one env-step budget.

    python recipes/probing_table.py out=probing.json                 # default preset, ~15 min on 2 CPU cores
    python recipes/probing_table.py preset=debug methods=[random,mist]
    python recipes/probing_table.py env=robosuite env.task=probe preset=robosuite_small out=robosuite.json

For each method of ``methods`` (``random``, ``diayn``, ``metra``, ``mist``, ``plan2explore``, ``curious_replay``; see
:mod:`mist_torchrl.exploration.probing`): collect ``budget.frames`` env steps, train the same DreamerV3
world model (model loss only; same architecture, same initial weights) for ``world_model.updates``
updates on them, then probe its posterior on fresh random-action episodes from random factor
configurations (two-layer MLP, 128 hidden, 40% of episodes fitted, 60% held out). Prints a markdown
table and writes ``{method: {factor: r2, ..., "average": r2}, "skill_stats": {...}, ...}`` to ``out``.

The explorers' networks read the raw observation (``skills.input=observation``, the default) or the latent of a
world model of their own, trained on their batches (``skills.input=latent``, paper Appendix C; not the probed
world model, which starts fresh for every method). Departure (issue 11 still to close): the separability
score selects skills, and trains the skill policy only with ``mist.separability_weight > 0``.

On the RoboSuite probing scene (``env=robosuite env.task=probe``, ``preset=robosuite_small``) the interventions are
the scene's variants (:class:`~mist_torchrl.envs.robosuite.ProbeSceneEnv`) and the table has the paper's columns.
"""

from __future__ import annotations

import contextlib
import copy
import gc
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mist_dreamer_utils import (
    CONFIG_DIR,
    SKILL_INPUTS,
    ConfigError,
    build_agent,
    build_env,
    check_writable_file,
    explorer_latent,
    in_run_folder,
    need,
    number,
    plain_world_model_config,
    positive_int,
    resolve_device,
    run_cli,
    run_job,
    validate_env,
)

from mist_torchrl import keys
from mist_torchrl.envs import FactoredPOMDPEnv, load_spec
from mist_torchrl.exploration import probing
from mist_torchrl.replay import replay_keys
from mist_torchrl.training import closing_env, seed_everything, write_json

PROBING_CONFIG_DIR = CONFIG_DIR / "probing"
PROBE_SEED_OFFSET = 10_000
COVERAGE_SEED_OFFSET = 20_000
OBS_NORM_SEED_OFFSET = 30_000


@dataclass(frozen=True)
class Scene:
    """What the recipe reads of the env it probes: a factored spec (``spec``), or the RoboSuite probing scene
    (``spec=None``; its interventions are the scene's variants, its hidden factors the cubes' mass and friction)."""

    name: str
    factor_names: tuple[str, ...]
    hidden_factors: tuple[str, ...]
    controllable: tuple[str, ...]
    episode_length: int
    spec: object | None = None


def _spec(cfg: DictConfig) -> Scene:
    if cfg.env.name == "robosuite":
        from mist_torchrl.envs.robosuite import PROBE_CONTROLLABLE, PROBE_FACTOR_NAMES

        e = cfg.env
        length = -(-e.horizon // e.action_repeat)
        if e.max_episode_steps is not None:
            length = min(length, e.max_episode_steps)
        hidden = tuple(n for n in PROBE_FACTOR_NAMES if n.endswith(("_mass", "_friction")))
        return Scene("robosuite/probe", PROBE_FACTOR_NAMES, hidden, PROBE_CONTROLLABLE, length)
    spec = load_spec(str(cfg.env.spec) if cfg.env.spec is not None else cfg.env.task)
    return Scene(f"factored/{spec.name}", tuple(spec.factor_names), tuple(spec.hidden_factors),
                 probing.controllable_factors(spec), spec.episode_length, spec)


def _probe_factors(cfg: DictConfig, spec: Scene) -> list[str]:
    """The factors mist intervenes on to score skills: ``all``, ``hidden`` (the spec's hidden factors, what a
    probing scaffold is built to show) or a list. On the RoboSuite scene the interventions are the scene's
    variants that change these factors (hidden: mass and friction; all: the rotations too)."""
    return probing.choose_factors(cfg.mist.factors, spec)


def mist_lengths(cfg: DictConfig, spec: Scene) -> dict[str, int | None]:
    """``mist.rollout_length`` and ``mist.segment_window`` with ``auto`` resolved from the spec
    (:func:`~mist_torchrl.exploration.probing.resolve_mist_lengths`: the reveal horizon of ``mist.factors``, the
    fewest steps under a constant action until they show; on the RoboSuite scene, which has no noise-free model
    for it, the whole episode); ``segment_window: null`` is the whole rollout. Also ``reveal_horizon``."""
    m = cfg.mist
    env = FactoredPOMDPEnv(spec.spec, num_envs=1) if spec.spec is not None else None
    return probing.resolve_mist_lengths(env, factors=_probe_factors(cfg, spec), segment_length=m.segment_length,
                                        rollout_length=m.rollout_length, segment_window=m.segment_window,
                                        episode_length=spec.episode_length)


def _standardizer(env_cfg: DictConfig, spec: Scene):
    """The observation standardiser (:func:`~mist_torchrl.exploration.probing.observation_standardizer`) from
    ``obs_norm.episodes`` random episodes of an env of its own, which is closed and freed before any other is built
    (a RoboSuite simulator holds about 0.2 GB)."""
    ref = build_env(env_cfg, num_envs=env_cfg.obs_norm.episodes, seed=env_cfg.seed + OBS_NORM_SEED_OFFSET)
    with closing_env(ref):
        norm = probing.observation_standardizer(ref, steps=spec.episode_length)
    if hasattr(ref.base_env, "free"):
        ref.base_env.free()
    del ref
    gc.collect()
    return norm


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
    """``mist.scoring_encoder`` with ``auto`` resolved (:func:`~mist_torchrl.exploration.probing.resolve_scoring_encoder`:
    the library's encoder when it has one, separability > 0, and the scoring is joint)."""
    m = cfg.mist
    return probing.resolve_scoring_encoder(m.scoring_encoder, scoring=m.scoring,
                                           separability_weight=m.separability_weight)


def scoring_split(cfg: DictConfig) -> str:
    """``mist.scoring_split`` with ``auto`` resolved (:func:`~mist_torchrl.exploration.probing.resolve_scoring_split`:
    ``heldout`` where the scoring is joint and ``budget.num_envs`` a multiple of 4, at least 8)."""
    return probing.resolve_scoring_split(cfg.mist.scoring_split, scoring=cfg.mist.scoring, num_envs=cfg.budget.num_envs)


def budget_split(cfg: DictConfig, spec) -> dict[str, int]:
    """Env steps of mist's phases: ``library`` (skill training), ``scoring`` (intervention rollouts) and
    ``probing`` (the kept skills), summing to ``budget.frames``."""
    b, m = cfg.budget, cfg.mist
    scoring = probing.scoring_frames(m.scoring, candidates=m.candidates, factors=len(_probe_factors(cfg, spec)),
                                     num_envs=b.num_envs, rollout_length=mist_lengths(cfg, spec)["rollout_length"])
    return probing.mist_phase_frames(b.frames, frames_per_batch=b.frames_per_batch,
                                     probing_fraction=m.probing_fraction, scoring=scoring)


def validate_probing_config(cfg: DictConfig) -> None:
    """Check every value the probing recipe reads; raise :class:`ConfigError` on the first bad one."""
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
         f"a non-empty list of {', '.join(probing.METHODS)}")
    for m in methods:
        need(m in probing.METHODS, "methods", m, f"unknown method; valid choices: {', '.join(probing.METHODS)}")
    need(len(set(methods)) == len(methods), "methods", list(methods), "each method at most once")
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
    spec = _spec(cfg)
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
    need(cfg.probe.init in ("auto", *probing.PROBE_INITS), "probe.init", cfg.probe.init,
         f"valid choices: auto, {', '.join(probing.PROBE_INITS)}")
    need(cfg.mist.library in probing.SKILL_LIBRARIES, "mist.library", cfg.mist.library,
         f"valid choices: {', '.join(probing.SKILL_LIBRARIES)}")
    number(cfg, "mist.probing_fraction", 0.0, 1.0, open_low=True)
    number(cfg, "mist.separability_weight", 0.0)
    need(cfg.mist.segment_at in probing.SEGMENT_AT, "mist.segment_at", cfg.mist.segment_at,
         f"valid choices: {', '.join(probing.SEGMENT_AT)}")
    if cfg.mist.rollout_length != "auto":
        need(isinstance(cfg.mist.rollout_length, int) and not isinstance(cfg.mist.rollout_length, bool)
             and cfg.mist.rollout_length >= 1, "mist.rollout_length", cfg.mist.rollout_length,
             "auto (from the spec's reveal horizon) or an integer >= 1")
    window = cfg.mist.segment_window
    if window not in ("auto", None):
        need(isinstance(window, int) and not isinstance(window, bool) and window >= cfg.mist.segment_length,
             "mist.segment_window", window,
             f"auto, null (the whole rollout) or an integer >= mist.segment_length={cfg.mist.segment_length}")
    need(cfg.mist.scoring in probing.SCORINGS, "mist.scoring", cfg.mist.scoring,
         f"valid choices: {', '.join(probing.SCORINGS)}")
    need(cfg.mist.scoring_encoder in ("auto", *probing.SCORING_ENCODERS), "mist.scoring_encoder",
         cfg.mist.scoring_encoder, f"valid choices: auto, {', '.join(probing.SCORING_ENCODERS)}")
    need(cfg.mist.scoring_split in ("auto", *probing.SCORING_SPLITS), "mist.scoring_split", cfg.mist.scoring_split,
         f"valid choices: auto, {', '.join(probing.SCORING_SPLITS)}")
    if cfg.mist.scoring_split == "heldout":
        need(cfg.mist.scoring == "joint", "mist.scoring_split", "heldout", "needs mist.scoring=joint")
        need(probing.heldout_envs_ok(cfg.budget.num_envs), "budget.num_envs", cfg.budget.num_envs,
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
            variant_indices(_probe_factors(cfg, spec))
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


@hydra.main(version_base="1.3", config_path="config/probing", config_name="config")
def main(cfg: DictConfig) -> None:
    run_job(cfg, validate=validate_probing_config, train=train)


def train(cfg: DictConfig, run_dir: Path | None = None) -> dict:
    """The whole table (``run_dir``: default hydra's run folder); every env it builds is closed on the way out."""
    return in_run_folder(cfg, run_dir, _run)


def world_model_config(cfg: DictConfig) -> DictConfig:
    """The world model every method's data trains (plain DreamerV3, MIST off)."""
    return plain_world_model_config(cfg)


def _run(cfg: DictConfig, envs: contextlib.ExitStack, run_dir: Path) -> dict:
    start = time.perf_counter()
    device = resolve_device(cfg)
    seed_everything(cfg.seed)
    b, s, m, w = cfg.budget, cfg.skills, cfg.mist, cfg.world_model
    spec = _spec(cfg)
    names = list(spec.factor_names)
    controllable = spec.controllable
    wm_cfg = world_model_config(cfg)

    env_cfg = cfg
    if spec.spec is None:  # the RoboSuite scene takes interventions only in one batched env (ProbeSceneEnv)
        env_cfg = copy.deepcopy(cfg)
        with open_dict(env_cfg):
            env_cfg.env.batched = True

    norm = _standardizer(env_cfg, spec) if observation_norm(cfg) else None

    def env(num_envs: int, seed: int):
        built = build_env(env_cfg, num_envs=num_envs, seed=seed)
        if norm is not None:
            built.append_transform(norm.clone())
        return envs.enter_context(closing_env(built))

    def bar(desc: str, total: int, unit: str):
        return tqdm(total=total, desc=desc, unit=unit, disable=not cfg.progress, dynamic_ncols=True, leave=False)

    probe_envs = cfg.probe.envs or cfg.probe.episodes  # simulators at once; the probe rolls them out in rounds
    probe_env = env(probe_envs, cfg.seed + PROBE_SEED_OFFSET)
    cover_env = env(cfg.coverage.episodes, cfg.seed + COVERAGE_SEED_OFFSET)
    obs_dim = int(probe_env.observation_spec[keys.OBSERVATION].shape[-1])
    keep = replay_keys(build_agent(wm_cfg, probe_env, "cpu").loss)
    split = budget_split(cfg, spec)
    lengths = mist_lengths(cfg, spec)
    libraries: dict[str, tuple] = {}

    def latent():
        """The explorer's own world model with skills.input=latent (after the library's seed), else None."""
        if s.input != "latent":
            return None
        return explorer_latent(cfg, probe_env, device, updates_per_frame=s.latent_updates_per_frame,
                               batch_size=w.batch_size, seq_len=w.seq_len, model_lr=w.model_lr, size=b.frames + 1)

    def new_library(name: str, separability_weight: float = 0.0) -> probing.SkillLibrary:
        torch.manual_seed(cfg.seed)
        return probing.SkillLibrary(name, obs_dim, probe_env.action_spec, skill_dim=s.dim, every=s.every,
                                    latent=latent(),
                                    num_cells=s.num_cells, depth=s.depth, lr=s.lr, gamma=s.gamma, tau=s.tau,
                                    alpha_init=s.alpha_init, batch_size=s.batch_size, buffer_size=s.buffer_size,
                                    utd_ratio=s.utd_ratio, device=device, separability_weight=separability_weight,
                                    segment_length=m.segment_length, encoder_dim=m.encoder_dim,
                                    encoder_hidden=m.encoder_hidden, encoder_lr=m.encoder_lr,
                                    segment_window=lengths["segment_window"])

    def new_explorer() -> probing.DisagreementExplorer:
        torch.manual_seed(cfg.seed)
        p = cfg.plan2explore
        return probing.DisagreementExplorer(obs_dim, probe_env.action_spec, members=p.members, latent=latent(),
                                            ensemble_hidden=p.hidden, ensemble_depth=p.depth, num_cells=s.num_cells,
                                            depth=s.depth, lr=s.lr, gamma=s.gamma, tau=s.tau,
                                            alpha_init=s.alpha_init, batch_size=s.batch_size,
                                            buffer_size=s.buffer_size, utd_ratio=s.utd_ratio, device=device)

    def train_library(library, train_env, frames: int, data, pbar) -> None:
        probing.collect(library.make_env(train_env), library.actor, frames, frames_per_batch=b.frames_per_batch,
                        data=data, on_batch=library.train_on, keep=keep, progress=pbar)

    def library_first_part(name: str, train_env, pbar):
        """The library after ``split["library"]`` env steps, and those steps (shared by ``name`` and mist)."""
        if name not in libraries:
            library, data = new_library(name), probing.ExplorationData()
            train_library(library, train_env, split["library"], data, pbar)
            libraries[name] = (library, data)
        else:
            pbar.update(split["library"])
        # what follows draws the same whether the first part ran now or before (in another method's row)
        torch.manual_seed(cfg.seed + 1)
        train_env.set_seed(cfg.seed + 1)
        return libraries[name]

    results, skill_stats, phases, per_factor = {}, {}, {}, {}
    random_cover = probing.coverage(cover_env, None, [names.index(f) for f in controllable], steps=spec.episode_length)
    for method in cfg.methods:
        t0 = time.perf_counter()
        torch.manual_seed(cfg.seed)  # a method's row does not depend on the methods before it
        train_env = env(b.num_envs, cfg.seed)
        pbar = bar(f"{method}: explore", b.frames, "frame")
        stats: dict = {}
        if method in ("random", "curious_replay"):
            data = probing.ExplorationData()
            probing.collect(train_env, None, b.frames, frames_per_batch=b.frames_per_batch, data=data, keep=keep,
                            progress=pbar)
            library, skills = None, None
        elif method in (*probing.SKILL_LIBRARIES, "plan2explore"):
            first, first_data = (library_first_part(method, train_env, pbar) if "mist" in cfg.methods
                                 and m.library == method and m.separability_weight == 0 else (None, None))
            if first is None:
                library = new_explorer() if method == "plan2explore" else new_library(method)
                data = probing.ExplorationData()
                train_library(library, train_env, b.frames, data, pbar)
            else:  # continue a copy: mist keeps the library as it was after the first part
                library, data = copy.deepcopy(first), first_data.copy()
                train_library(library, train_env, b.frames - split["library"], data, pbar)
            skills = None
            rewards = library.history["intrinsic_reward"]
            quarter = max(len(rewards) // 4, 1)
            stats["intrinsic_reward_first_quarter"] = sum(rewards[:quarter]) / quarter
            stats["intrinsic_reward_last_quarter"] = sum(rewards[-quarter:]) / quarter
            stats["sac_updates"] = library.updates
        else:  # mist
            if m.separability_weight > 0:  # its own library, trained with separability in the SAC reward
                library, first_data = new_library(m.library, m.separability_weight), probing.ExplorationData()
                stats.update({f"library_{k}": v for k, v in probing.library_phase(
                    library, train_env, split["library"], data=first_data, frames_per_batch=b.frames_per_batch,
                    factors=_probe_factors(cfg, spec), rollout_length=lengths["rollout_length"], seed=cfg.seed,
                    keep=keep, progress=pbar).items()})
            else:  # the library's first part, shared with that method's own row
                library, first_data = library_first_part(m.library, train_env, pbar)
            data = first_data.copy()
            phase = probing.mist_probing(
                library, train_env, split["probing"], data=data, candidates=m.candidates,
                factors=_probe_factors(cfg, spec), rollout_length=lengths["rollout_length"],
                segment_length=m.segment_length, segment_at=m.segment_at, keep_skills=m.keep, encoder_dim=m.encoder_dim,
                encoder_hidden=m.encoder_hidden, encoder_updates=m.encoder_updates, encoder_lr=m.encoder_lr,
                seed=cfg.seed, frames_per_batch=b.frames_per_batch, keep=keep, scoring=m.scoring,
                scoring_encoder=scoring_encoder(cfg), segment_window=lengths["segment_window"],
                scoring_split=scoring_split(cfg), progress=pbar)
            skills, scores, order, sep = phase["skills"], phase["scores"], phase["order"], phase["separability"]
            scored = len(first_data.batches) + phase["scoring_batches"]
            for part, batches in (("scoring", data.batches[len(first_data.batches):scored]),
                                  ("kept_skills", data.batches[scored:])):
                if spec.spec is not None:  # the factored POMDP knows when a hidden factor shows
                    stats[f"revealed_fraction_{part}"] = probing.revealed_fraction(probe_env.base_env,
                                                                                   probing.ExplorationData(batches))
            stats.update(sep, candidate_scores=[round(float(x), 4) for x in scores],
                         kept=[int(i) for i in order[:m.keep]], phase_frames=split, lengths=lengths,
                         scoring=m.scoring, scoring_encoder=scoring_encoder(cfg), scoring_split=scoring_split(cfg))
        pbar.close()
        if data.frames != b.frames:
            raise RuntimeError(f"{method} collected {data.frames} env steps, not budget.frames={b.frames}")
        explore_s = time.perf_counter() - t0
        if hasattr(train_env.base_env, "free"):  # the RoboSuite scene: this method's simulators are done
            train_env.base_env.free()
        if spec.spec is not None:
            stats["revealed_fraction"] = probing.revealed_fraction(probe_env.base_env, data)
        if library is not None:
            cover_env.set_seed(cfg.seed + COVERAGE_SEED_OFFSET)  # the same start states for every method
            cover_skill_env = library.make_env(cover_env, skills)
            roll = probing.rollout_policy(cover_skill_env, library.actor, spec.episode_length)
            stats.update(library.stats(roll))
            stats["coverage"] = probing.coverage(cover_skill_env, library.actor,
                                                 [names.index(f) for f in controllable], steps=spec.episode_length)
        stats["coverage_random"] = random_cover
        if library is not None and library.latent is not None:  # skills.input=latent: the explorer's world model
            stats["latent_world_model_updates"] = library.latent.updates
            stats["latent_world_model_losses"] = {k: round(v, 4) for k, v in library.latent.losses[-1].items()}
        torch.manual_seed(cfg.seed)  # the same initial world model for every method
        parts = build_agent(wm_cfg, probe_env, device)
        pbar = bar(f"{method}: world model", w.updates, "update")
        losses = probing.train_world_model(parts, data, updates=w.updates, batch_size=w.batch_size,
                                           seq_len=w.seq_len, model_lr=w.model_lr, device=device, progress=pbar,
                                           curious_replay=(OmegaConf.to_container(cfg.curious_replay)
                                                           if method == "curious_replay" else None))
        pbar.close()
        wm_s = time.perf_counter() - t0 - explore_s
        # The probe env is re-seeded so that every method is probed on the same episodes.
        results[method] = probing.probe_world_model(parts, probe_env, steps=cfg.probe.steps, seed=cfg.seed,
                                                    probe_steps=cfg.probe.fit_steps, init=probe_init(cfg),
                                                    device=device, rounds=cfg.probe.episodes // probe_envs,
                                                    env_seed=cfg.seed + PROBE_SEED_OFFSET)
        if spec.spec is None:  # the paper's columns (cube position, orientation, ... mass)
            per_factor[method] = results[method]
            results[method] = probe_groups(results[method])
        skill_stats[method] = stats
        phases[method] = {"explore_s": round(explore_s, 1), "world_model_s": round(wm_s, 1),
                          "probe_s": round(time.perf_counter() - t0 - explore_s - wm_s, 1),
                          "final_model_losses": {k: round(v, 4) for k, v in losses.items()}}

    payload = {**results, "skill_stats": skill_stats, "timing": phases,
               **({"per_factor": per_factor} if per_factor else {}),
               "setup": {"env": spec.name, "seed": cfg.seed, "frames_per_method": b.frames,
                         "world_model_updates": w.updates, "controllable_factors": list(controllable),
                         "observation_norm": observation_norm(cfg),
                         "probe": {"episodes": cfg.probe.episodes, "steps": cfg.probe.steps,
                                   "init": probe_init(cfg), "hidden_factors": list(spec.hidden_factors)},
                         "wall_time_s": round(time.perf_counter() - start, 1)}}
    if cfg.out is not None:
        write_json(cfg.out, payload)
    print(markdown(results, names if spec.spec is not None else list(next(iter(results.values())))[:-1]))
    return payload


PAPER_AVERAGE = ("C-pos", "C-orient", "G-pos", "G-orient", "G-openness", "C-mass")
"""The columns the paper's RoboSuite average is taken over (every column but the size)."""


def probe_groups(r2: dict[str, float]) -> dict[str, float]:
    """The RoboSuite scene's per-factor R^2 in the paper's columns (mean over each column's factors, as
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


def markdown(results: dict, names: list[str]) -> str:
    """The probing table: one row per method, one column per factor and the average (R^2)."""
    header = "| method | " + " | ".join(names) + " | average |"
    lines = [header, "|" + "---|" * (len(names) + 2)]
    for method, r2 in results.items():
        lines.append(f"| {method} | " + " | ".join(f"{r2[n]:.2f}" for n in names) + f" | {r2['average']:.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    run_cli(sys.argv[1:], config_dir=PROBING_CONFIG_DIR, validate=validate_probing_config)
    main()
