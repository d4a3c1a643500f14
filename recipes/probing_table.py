"""The paper's probing table (tab:representation): which exploration data lets the same world model
recover the factors best, at one env-step budget.

    python recipes/probing_table.py out=probing.json                 # default preset, ~15 min on 2 CPU cores
    python recipes/probing_table.py preset=debug methods=[random,mist]
    python recipes/probing_table.py env=robosuite env.task=probe preset=robosuite_small out=robosuite.json

For each method of ``methods`` (``random``, ``diayn``, ``metra``, ``mist``, ``plan2explore``, ``curious_replay``; see
:mod:`mist_torchrl.exploration`): collect ``budget.frames`` env steps, train the same DreamerV3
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

This file builds the envs, world model and explorers from the config; the per-method loop is
:func:`mist_torchrl.exploration.probing_table`, and the checks of the config are ``probing_config.py``.
"""

from __future__ import annotations

import contextlib
import copy
import gc
import sys
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf, open_dict

sys.path.insert(0, str(Path(__file__).resolve().parent))

from config_checks import CONFIG_DIR, in_run_folder, resolve_device, run_cli, run_job
from dreamer_builders import build_agent, build_env, explorer_latent, plain_world_model_config
from probing_config import (
    budget_split,
    mist_lengths,
    observation_norm,
    probe_factors,
    probe_init,
    scene,
    scoring_encoder,
    scoring_split,
    validate_probing_config,
)

from mist_torchrl import exploration, keys
from mist_torchrl.evaluation.results import write_json
from mist_torchrl.evaluation.tables import probing_markdown
from mist_torchrl.exploration.table import COVERAGE_SEED_OFFSET, PROBE_SEED_OFFSET, probing_table
from mist_torchrl.training import closing_env, seed_everything

PROBING_CONFIG_DIR = CONFIG_DIR / "probing"
OBS_NORM_SEED_OFFSET = 30_000


@hydra.main(version_base="1.3", config_path="config/probing", config_name="config")
def main(cfg: DictConfig) -> None:
    run_job(cfg, validate=validate_probing_config, train=train)


def train(cfg: DictConfig, run_dir: Path | None = None) -> dict:
    """The whole table (``run_dir``: default hydra's run folder); every env it builds is closed on the way out."""
    return in_run_folder(cfg, run_dir, _run)


def world_model_config(cfg: DictConfig) -> DictConfig:
    """The world model every method's data trains (plain DreamerV3, MIST off)."""
    return plain_world_model_config(cfg)


def _standardizer(env_cfg: DictConfig, spec):
    """The observation standardiser (:func:`~mist_torchrl.exploration.observation_standardizer`) from
    ``obs_norm.episodes`` random episodes of an env of its own, which is closed and freed before any other is built
    (a RoboSuite simulator holds about 0.2 GB)."""
    ref = build_env(env_cfg, num_envs=env_cfg.obs_norm.episodes, seed=env_cfg.seed + OBS_NORM_SEED_OFFSET)
    with closing_env(ref):
        norm = exploration.observation_standardizer(ref, steps=spec.episode_length)
    if hasattr(ref.base_env, "free"):
        ref.base_env.free()
    del ref
    gc.collect()
    return norm



def _run(cfg: DictConfig, envs: contextlib.ExitStack, run_dir: Path) -> dict:
    start = time.perf_counter()
    device = resolve_device(cfg)
    seed_everything(cfg.seed)
    b, s, m, w = cfg.budget, cfg.skills, cfg.mist, cfg.world_model
    spec = scene(cfg)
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

    probe_envs = cfg.probe.envs or cfg.probe.episodes  # simulators at once; the probe rolls them out in rounds
    probe_env = env(probe_envs, cfg.seed + PROBE_SEED_OFFSET)
    cover_env = env(cfg.coverage.episodes, cfg.seed + COVERAGE_SEED_OFFSET)
    obs_dim = int(probe_env.observation_spec[keys.OBSERVATION].shape[-1])
    lengths = mist_lengths(cfg, spec)
    sac = {"num_cells": s.num_cells, "depth": s.depth, "lr": s.lr, "gamma": s.gamma, "tau": s.tau,
           "alpha_init": s.alpha_init, "batch_size": s.batch_size, "buffer_size": s.buffer_size,
           "utd_ratio": s.utd_ratio, "device": device}

    def latent():
        """The explorer's own world model with skills.input=latent (after the library's seed), else None."""
        if s.input != "latent":
            return None
        return explorer_latent(cfg, probe_env, device, updates_per_frame=s.latent_updates_per_frame,
                               batch_size=w.batch_size, seq_len=w.seq_len, model_lr=w.model_lr, size=b.frames + 1)

    def library(name: str, separability_weight: float) -> exploration.SkillLibrary:
        return exploration.SkillLibrary(name, obs_dim, probe_env.action_spec, skill_dim=s.dim, every=s.every,
                                        latent=latent(), **sac, separability_weight=separability_weight,
                                        segment_length=m.segment_length, encoder_dim=m.encoder_dim,
                                        encoder_hidden=m.encoder_hidden, encoder_lr=m.encoder_lr,
                                        segment_window=lengths["segment_window"])

    def explorer() -> exploration.DisagreementExplorer:
        p = cfg.plan2explore
        return exploration.DisagreementExplorer(obs_dim, probe_env.action_spec, members=p.members, latent=latent(),
                                                ensemble_hidden=p.hidden, ensemble_depth=p.depth, **sac)

    mist = {"candidates": m.candidates, "factors": probe_factors(cfg, spec), "rollout_length": lengths["rollout_length"],
            "segment_length": m.segment_length, "segment_at": m.segment_at, "keep_skills": m.keep,
            "encoder_dim": m.encoder_dim, "encoder_hidden": m.encoder_hidden, "encoder_updates": m.encoder_updates,
            "encoder_lr": m.encoder_lr, "scoring": m.scoring, "scoring_encoder": scoring_encoder(cfg),
            "segment_window": lengths["segment_window"], "scoring_split": scoring_split(cfg)}
    table = probing_table(
        list(cfg.methods), scene=spec, probe_env=probe_env, coverage_env=cover_env,
        make_train_env=lambda: env(b.num_envs, cfg.seed), make_world_model=lambda e, d: build_agent(wm_cfg, e, d),
        make_library=library, make_explorer=explorer, seed=cfg.seed, device=device, frames=b.frames,
        frames_per_batch=b.frames_per_batch, world_model_updates=w.updates, batch_size=w.batch_size,
        seq_len=w.seq_len, model_lr=w.model_lr, probe_steps=cfg.probe.steps, fit_steps=cfg.probe.fit_steps,
        probe_init=probe_init(cfg), probe_rounds=cfg.probe.episodes // probe_envs, mist=mist, mist_library=m.library,
        separability_weight=m.separability_weight, phase_frames=budget_split(cfg, spec), mist_lengths=lengths,
        curious_replay=OmegaConf.to_container(cfg.curious_replay), progress=cfg.progress)
    payload = {**table, "setup": {
        "env": spec.name, "seed": cfg.seed, "frames_per_method": b.frames, "world_model_updates": w.updates,
        "controllable_factors": list(spec.controllable), "observation_norm": observation_norm(cfg),
        "probe": {"episodes": cfg.probe.episodes, "steps": cfg.probe.steps, "init": probe_init(cfg),
                  "hidden_factors": list(spec.hidden_factors)},
        "wall_time_s": round(time.perf_counter() - start, 1)}}
    if cfg.out is not None:
        write_json(cfg.out, payload)
    results = {k: table[k] for k in cfg.methods}
    names = list(spec.factor_names) if spec.spec is not None else list(next(iter(results.values())))[:-1]
    print(probing_markdown(results, names))
    return payload


if __name__ == "__main__":
    run_cli(sys.argv[1:], config_dir=PROBING_CONFIG_DIR, validate=validate_probing_config)
    main()
