"""The probing phase of ``mist_dreamer.py`` (``exploration.*``): its checks, and its run from the config."""

from __future__ import annotations

import math
import time

from config_checks import need, number, positive_int
from dreamer_builders import explorer_latent
from omegaconf import DictConfig, ListConfig

from mist_torchrl import exploration, keys
from mist_torchrl.envs import (
    FactoredPOMDPEnv,
    load_spec,
)

EXPLORATION = ("none", "random", "diayn", "metra", "mist", "plan2explore", "curious_replay")


SKILL_INPUTS = ("observation", "latent")
"""What the explorers' networks read (``skills.input``): the raw observation, or a world model's latent."""


def exploration_frames(cfg: DictConfig) -> int:
    """Env steps of the probing phase: ``exploration.fraction`` of ``collector.total_frames`` in whole collector
    batches (0 for ``exploration.method=none``)."""
    c, e = cfg.collector, cfg.exploration
    if e.method == "none":
        return 0
    return int(e.fraction * c.total_frames) // c.frames_per_batch * c.frames_per_batch


def mist_probe_factors(cfg: DictConfig, spec) -> list[str]:
    """``exploration.mist.factors`` as a list of the factored spec's factors."""
    from mist_torchrl.exploration import choose_factors

    return choose_factors(cfg.exploration.mist.factors, spec)


def mist_lengths(cfg: DictConfig, env) -> dict:
    """``exploration.mist.rollout_length`` / ``segment_window`` with ``auto`` resolved on the factored POMDP
    ``env`` (:func:`mist_torchrl.exploration.resolve_mist_lengths`), and the ``reveal_horizon``."""
    from mist_torchrl.exploration import resolve_mist_lengths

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
    from mist_torchrl import exploration

    need(m.scoring in exploration.SCORINGS, "exploration.mist.scoring", m.scoring,
         f"valid choices: {', '.join(exploration.SCORINGS)}")
    need(m.scoring_encoder in ("auto", *exploration.SCORING_ENCODERS), "exploration.mist.scoring_encoder",
         m.scoring_encoder, f"valid choices: auto, {', '.join(exploration.SCORING_ENCODERS)}")
    need(m.scoring_split in ("auto", *exploration.SCORING_SPLITS), "exploration.mist.scoring_split", m.scoring_split,
         f"valid choices: auto, {', '.join(exploration.SCORING_SPLITS)}")
    if m.scoring_split == "heldout":
        need(m.scoring == "joint", "exploration.mist.scoring_split", "heldout", "needs exploration.mist.scoring=joint")
        need(exploration.heldout_envs_ok(c.num_envs), "collector.num_envs", c.num_envs,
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
    scoring = exploration.scoring_frames(m.scoring, candidates=m.candidates, factors=len(factors), num_envs=c.num_envs,
                                         rollout_length=lengths["rollout_length"])
    split = exploration.mist_phase_frames(frames, frames_per_batch=c.frames_per_batch,
                                          probing_fraction=m.probing_fraction, scoring=scoring)
    need(split["library"] > 0, "exploration.mist.probing_fraction", m.probing_fraction,
         f"leaves no collector batch of the {frames}-step probing phase for the skill library")
    need(split["probing"] >= 0, "exploration.mist.candidates", m.candidates,
         f"the scoring rollouts ({scoring} steps) exceed mist's share of the {frames}-step probing phase "
         f"({frames - split['library']}); lower exploration.mist.candidates / rollout_length, "
         + ("use exploration.mist.scoring=joint, " if m.scoring == "per_factor" else "")
         + "raise exploration.mist.probing_fraction or exploration.fraction")


def explore_phase(cfg: DictConfig, env, frames: int, *, keep, device) -> tuple:
    """The probing phase of ``exploration.method`` on ``env`` (:func:`mist_torchrl.exploration.explore`):
    its batches and stats."""
    e, s = cfg.exploration, cfg.exploration.skills
    method = e.method
    obs_dim = int(env.observation_spec[keys.OBSERVATION].shape[-1])
    sac = {"num_cells": s.num_cells, "depth": s.depth, "lr": s.lr, "batch_size": s.batch_size,
           "utd_ratio": s.utd_ratio, "device": device}
    library, mist, lengths = None, None, None
    if s.input == "latent" and method in ("diayn", "metra", "mist", "plan2explore"):
        sac["latent"] = explorer_latent(cfg, env, device, updates_per_frame=s.latent_updates_per_frame,
                                        batch_size=cfg.replay_buffer.batch_size, seq_len=cfg.replay_buffer.seq_len,
                                        model_lr=cfg.optim.model_lr, size=frames + 1)
    if method == "mist":  # rollout_length / segment_window: auto resolved from the spec's reveal horizon
        lengths = mist_lengths(cfg, env)
    if method in ("diayn", "metra", "mist"):
        extra = ({"separability_weight": e.mist.separability_weight, "segment_length": e.mist.segment_length,
                  "segment_window": lengths["segment_window"]} if method == "mist" else {})
        library = exploration.SkillLibrary("metra" if method == "mist" else method, obs_dim, env.action_spec,
                                           skill_dim=s.dim, every=s.every, **sac, **extra)
    elif method == "plan2explore":
        p = e.plan2explore
        library = exploration.DisagreementExplorer(obs_dim, env.action_spec, members=p.members,
                                                   ensemble_hidden=p.hidden, ensemble_depth=s.depth, **sac)
    if method == "mist":
        m = e.mist
        mist = {"probing_fraction": m.probing_fraction, "candidates": m.candidates, "keep_skills": m.keep,
                "factors": mist_probe_factors(cfg, env.base_env.spec_), "rollout_length": lengths["rollout_length"],
                "segment_length": m.segment_length, "segment_window": lengths["segment_window"],
                "scoring": m.scoring, "encoder_updates": m.encoder_updates,
                "scoring_split": exploration.resolve_scoring_split(m.scoring_split, scoring=m.scoring,
                                                                   num_envs=env.batch_size[0]),
                "scoring_encoder": exploration.resolve_scoring_encoder(m.scoring_encoder, scoring=m.scoring,
                                                                       separability_weight=m.separability_weight)}
    t0 = time.perf_counter()
    data, stats = exploration.explore(method, env, frames, frames_per_batch=cfg.collector.frames_per_batch,
                                      library=library, mist=mist, keep=keep, seed=cfg.seed)
    if "latent" in sac:
        stats["latent_world_model_updates"] = sac["latent"].updates
    stats["seconds"] = round(time.perf_counter() - t0, 2)
    stats["frames"] = data.frames
    if method == "mist":
        stats["resolved"] = {**lengths, "scoring": mist["scoring"], "scoring_encoder": mist["scoring_encoder"],
                             "scoring_split": mist["scoring_split"]}
    return data, stats
