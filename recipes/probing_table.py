"""The paper's probing table (tab:representation): which exploration data lets the same world model
recover the factors best, at one env-step budget.

    python recipes/probing_table.py out=probing.json                 # default preset, ~15 min on 2 CPU cores
    python recipes/probing_table.py preset=debug methods=[random,mist]

For each method of ``methods`` (``random``, ``diayn``, ``metra``, ``mist``, ``plan2explore``, ``curious_replay``; see
:mod:`mist_torchrl.exploration.probing`): collect ``budget.frames`` env steps, train the same DreamerV3
world model (model loss only; same architecture, same initial weights) for ``world_model.updates``
updates on them, then probe its posterior on fresh random-action episodes from random factor
configurations (two-layer MLP, 128 hidden, 40% of episodes fitted, 60% held out). Prints a markdown
table and writes ``{method: {factor: r2, ..., "average": r2}, "skill_stats": {...}, ...}`` to ``out``.

Departures (issue 11 still to close): the skill policy and the skill networks read the raw
observation (concatenated with the skill), not the frozen world model's latent; the separability
score selects skills, and trains the skill policy only with ``mist.separability_weight > 0``; Plan2Explore's ensemble reads the raw observation
and predicts the next one (not the world model's latent); only the factored POMDP (``reset_with``).
"""

from __future__ import annotations

import contextlib
import copy
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mist_dreamer_utils import (
    CONFIG_DIR,
    ConfigError,
    build_agent,
    build_env,
    check_writable_file,
    in_run_folder,
    need,
    number,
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


def _spec(cfg: DictConfig):
    return load_spec(str(cfg.env.spec) if cfg.env.spec is not None else cfg.env.task)


def _probe_factors(cfg: DictConfig, spec) -> list[str]:
    """The factors mist intervenes on to score skills: ``all``, ``hidden`` (the spec's hidden factors, what a
    probing scaffold is built to show) or a list."""
    if cfg.mist.factors == "all":
        return list(spec.factor_names)
    if cfg.mist.factors == "hidden":
        return list(spec.hidden_factors)
    return list(cfg.mist.factors)


def mist_lengths(cfg: DictConfig, spec) -> dict[str, int | None]:
    """``mist.rollout_length`` and ``mist.segment_window`` with ``auto`` resolved from the spec: the
    :func:`~mist_torchrl.exploration.probing.reveal_horizon` of ``mist.factors`` (fewest steps under a constant
    action until they show) through :func:`~mist_torchrl.exploration.probing.separability_lengths`;
    ``segment_window: null`` is the whole rollout. Also ``reveal_horizon``."""
    m = cfg.mist
    factored = FactoredPOMDPEnv(spec, num_envs=1)
    horizon = probing.reveal_horizon(factored, _probe_factors(cfg, spec))
    auto = probing.separability_lengths(horizon, episode_length=spec.episode_length, segment_length=m.segment_length)
    length = auto["rollout_length"] if m.rollout_length == "auto" else m.rollout_length
    if m.segment_window == "auto":
        window = auto["segment_window"] if m.rollout_length == "auto" else max(
            (length - (horizon or 0)) // m.segment_length * m.segment_length, m.segment_length)
    else:
        window = m.segment_window
    return {"rollout_length": length, "segment_window": window, "reveal_horizon": horizon}


def scoring_encoder(cfg: DictConfig) -> str:
    """``mist.scoring_encoder`` with ``auto`` resolved: the library's encoder when it has one (separability > 0)."""
    m = cfg.mist
    if m.scoring_encoder != "auto":
        return m.scoring_encoder
    return "library" if m.separability_weight > 0 and m.scoring == "joint" else "fresh"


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
    need(cfg.env.name == "factored", "env", cfg.env.name,
         "valid choices: factored (interventions need FactoredPOMDPEnv.reset_with; the RoboSuite probe scene is not wired yet)")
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
    if cfg.skills.every is not None:
        positive_int(cfg, "skills.every")
    for key in ("skills.lr", "mist.encoder_lr", "world_model.model_lr"):
        number(cfg, key, 0.0, 1.0, open_low=True)
    number(cfg, "skills.gamma", 0.0, 1.0, open_low=True)
    number(cfg, "skills.tau", 0.0, 1.0, open_low=True)
    number(cfg, "skills.alpha_init", 0.0, open_low=True)
    number(cfg, "skills.utd_ratio", 0.0, open_low=True)
    b = cfg.budget
    need(b.frames_per_batch % b.num_envs == 0, "budget.frames_per_batch", b.frames_per_batch,
         f"must be a multiple of budget.num_envs={b.num_envs}")
    need(b.frames % b.frames_per_batch == 0, "budget.frames", b.frames,
         f"must be a multiple of budget.frames_per_batch={b.frames_per_batch}")
    spec = _spec(cfg)
    seq_len = cfg.world_model.seq_len
    need(seq_len <= spec.episode_length, "world_model.seq_len", seq_len,
         f"longer than an episode of factored/{spec.name}: valid 1..{spec.episode_length}")
    need(b.frames >= b.num_envs * seq_len, "budget.frames", b.frames,
         f"no env row would reach world_model.seq_len={seq_len} steps: at least {b.num_envs * seq_len}")
    need(cfg.probe.steps <= spec.episode_length, "probe.steps", cfg.probe.steps,
         f"valid 1..{spec.episode_length} (one episode of factored/{spec.name})")
    need(cfg.probe.init in probing.PROBE_INITS, "probe.init", cfg.probe.init,
         f"valid choices: {', '.join(probing.PROBE_INITS)}")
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
    if cfg.mist.scoring_encoder == "library":
        need(cfg.mist.separability_weight > 0 and cfg.mist.scoring == "joint", "mist.scoring_encoder", "library",
             "needs mist.separability_weight > 0 (the library's encoder) and mist.scoring=joint (its segments)")
    factors = cfg.mist.factors
    if factors == "hidden":
        need(len(spec.hidden_factors) > 0, "mist.factors", factors,
             f"factored/{spec.name} has no hidden factors (observed: false); use all or a list of "
             f"{', '.join(spec.factor_names)}")
    elif factors != "all":
        need(isinstance(factors, ListConfig) and len(factors) > 0, "mist.factors", factors,
             f"all, hidden, or a list of factors of factored/{spec.name}: {', '.join(spec.factor_names)}")
        for f in factors:
            need(f in spec.factor_names, "mist.factors", f,
                 f"unknown factor; valid factors of factored/{spec.name}: {', '.join(spec.factor_names)}")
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
        need(split["probing"] >= 0, "mist.candidates", m.candidates,
             f"the scoring rollouts (candidates x factors x num_envs x rollout_length = {split['scoring']} steps) "
             f"exceed the probing phase ({split['scoring'] + split['probing']} of budget.frames={b.frames}); "
             f"lower mist.candidates / mist.rollout_length, use mist.scoring=joint or raise mist.probing_fraction")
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
    """The subset of ``mist_dreamer``'s config that :func:`build_agent` reads: plain DreamerV3 (MIST off)."""
    return OmegaConf.create({
        "networks": OmegaConf.to_container(cfg.networks), "loss": OmegaConf.to_container(cfg.loss),
        "mist": {"enabled": False, "latent": "stock", "imagination_reward": "world_model",
                 "decoder_task_grad": True, "task_kl": 0.0, "world_model_heads": "task"},
    })


def _run(cfg: DictConfig, envs: contextlib.ExitStack, run_dir: Path) -> dict:
    start = time.perf_counter()
    device = resolve_device(cfg)
    seed_everything(cfg.seed)
    b, s, m, w = cfg.budget, cfg.skills, cfg.mist, cfg.world_model
    spec = _spec(cfg)
    names = list(spec.factor_names)
    controllable = probing.controllable_factors(spec)
    wm_cfg = world_model_config(cfg)

    def env(num_envs: int, seed: int):
        return envs.enter_context(closing_env(build_env(cfg, num_envs=num_envs, seed=seed)))

    def bar(desc: str, total: int, unit: str):
        return tqdm(total=total, desc=desc, unit=unit, disable=not cfg.progress, dynamic_ncols=True, leave=False)

    probe_env = env(cfg.probe.episodes, cfg.seed + PROBE_SEED_OFFSET)
    cover_env = env(cfg.coverage.episodes, cfg.seed + COVERAGE_SEED_OFFSET)
    obs_dim = int(probe_env.observation_spec[keys.OBSERVATION].shape[-1])
    keep = replay_keys(build_agent(wm_cfg, probe_env, "cpu").loss)
    split = budget_split(cfg, spec)
    lengths = mist_lengths(cfg, spec)
    libraries: dict[str, tuple] = {}

    def new_library(name: str, separability_weight: float = 0.0) -> probing.SkillLibrary:
        torch.manual_seed(cfg.seed)
        return probing.SkillLibrary(name, obs_dim, probe_env.action_spec, skill_dim=s.dim, every=s.every,
                                    num_cells=s.num_cells, depth=s.depth, lr=s.lr, gamma=s.gamma, tau=s.tau,
                                    alpha_init=s.alpha_init, batch_size=s.batch_size, buffer_size=s.buffer_size,
                                    utd_ratio=s.utd_ratio, device=device, separability_weight=separability_weight,
                                    segment_length=m.segment_length, encoder_dim=m.encoder_dim,
                                    encoder_hidden=m.encoder_hidden, encoder_lr=m.encoder_lr,
                                    segment_window=lengths["segment_window"])

    def new_explorer() -> probing.DisagreementExplorer:
        torch.manual_seed(cfg.seed)
        p = cfg.plan2explore
        return probing.DisagreementExplorer(obs_dim, probe_env.action_spec, members=p.members,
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
        return libraries[name]

    results, skill_stats, phases = {}, {}, {}
    random_cover = probing.coverage(cover_env, None, [names.index(f) for f in controllable], steps=spec.episode_length)
    for method in cfg.methods:
        t0 = time.perf_counter()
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
                scoring_encoder=scoring_encoder(cfg), segment_window=lengths["segment_window"], progress=pbar)
            skills, scores, order, sep = phase["skills"], phase["scores"], phase["order"], phase["separability"]
            scored = len(first_data.batches) + phase["scoring_batches"]
            for part, batches in (("scoring", data.batches[len(first_data.batches):scored]),
                                  ("kept_skills", data.batches[scored:])):
                stats[f"revealed_fraction_{part}"] = probing.revealed_fraction(probe_env.base_env,
                                                                               probing.ExplorationData(batches))
            stats.update(sep, candidate_scores=[round(float(x), 4) for x in scores],
                         kept=[int(i) for i in order[:m.keep]], phase_frames=split, lengths=lengths,
                         scoring=m.scoring, scoring_encoder=scoring_encoder(cfg))
        pbar.close()
        if data.frames != b.frames:
            raise RuntimeError(f"{method} collected {data.frames} env steps, not budget.frames={b.frames}")
        explore_s = time.perf_counter() - t0
        stats["revealed_fraction"] = probing.revealed_fraction(probe_env.base_env, data)
        if library is not None:
            cover_skill_env = library.make_env(cover_env, skills)
            roll = probing.rollout_policy(cover_skill_env, library.actor, spec.episode_length)
            stats.update(library.stats(roll))
            stats["coverage"] = probing.coverage(cover_skill_env, library.actor,
                                                 [names.index(f) for f in controllable], steps=spec.episode_length)
        stats["coverage_random"] = random_cover
        torch.manual_seed(cfg.seed)  # the same initial world model for every method
        parts = build_agent(wm_cfg, probe_env, device)
        pbar = bar(f"{method}: world model", w.updates, "update")
        losses = probing.train_world_model(parts, data, updates=w.updates, batch_size=w.batch_size,
                                           seq_len=w.seq_len, model_lr=w.model_lr, device=device, progress=pbar,
                                           curious_replay=(OmegaConf.to_container(cfg.curious_replay)
                                                           if method == "curious_replay" else None))
        pbar.close()
        wm_s = time.perf_counter() - t0 - explore_s
        results[method] = probing.probe_world_model(parts, probe_env, steps=cfg.probe.steps, seed=cfg.seed,
                                                    probe_steps=cfg.probe.fit_steps, init=cfg.probe.init,
                                                    device=device)
        skill_stats[method] = stats
        phases[method] = {"explore_s": round(explore_s, 1), "world_model_s": round(wm_s, 1),
                          "probe_s": round(time.perf_counter() - t0 - explore_s - wm_s, 1),
                          "final_model_losses": {k: round(v, 4) for k, v in losses.items()}}

    payload = {**results, "skill_stats": skill_stats, "timing": phases,
               "setup": {"env": f"factored/{spec.name}", "seed": cfg.seed, "frames_per_method": b.frames,
                         "world_model_updates": w.updates, "controllable_factors": list(controllable),
                         "probe": {"episodes": cfg.probe.episodes, "steps": cfg.probe.steps,
                                   "init": cfg.probe.init, "hidden_factors": list(spec.hidden_factors)},
                         "wall_time_s": round(time.perf_counter() - start, 1)}}
    if cfg.out is not None:
        write_json(cfg.out, payload)
    print(markdown(results, names))
    return payload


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
