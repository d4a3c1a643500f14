"""Train DreamerV3 (and, as switches, MIST-WM) with TorchRL on any supported suite.

    python recipes/mist_dreamer.py                       # built-in factored POMDP, CPU, minutes
    python recipes/mist_dreamer.py preset=debug          # tiny sizes, < 1 minute
    python recipes/mist_dreamer.py env.task=pixels collector.total_frames=100000 device=cuda
    python recipes/mist_dreamer.py checkpoint.every=10000
    python recipes/mist_dreamer.py resume=runs/<date>/<time>/checkpoints

The loop, top to bottom: a TorchRL ``Collector`` runs the recurrent policy in a
batched env; transitions go to a ``ReplayBuffer`` whose ``SliceSampler`` returns
``[batch, seq_len]`` sequences; each update is one ``DreamerV3OptimizationStepper``
step over ``DreamerV3Loss`` (world model + actor + value, one backward); updates
per env step follow ``optim.train_ratio`` through ``DreamerV3UpdateRatio``.
Evaluation runs the deterministic policy on fixed evaluation episodes next to a
random and (factored env) an oracle policy.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mist_dreamer_utils import (
    ConfigError,
    build_agent,
    build_collector,
    build_env,
    build_logger,
    build_optimizer,
    build_replay_buffer,
    compile_regions,
    distributed_collection,
    exploration_frames,
    explorer_latent,
    in_run_folder,
    mist_lengths,
    mist_probe_factors,
    resolve_checkpoint,
    resolve_device,
    run_cli,
    run_job,
    task_descriptor_in_use,
    validate_config,
    warmup_frames as first_update_frames,
)
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3UpdateRatio

from mist_torchrl import keys
from mist_torchrl.checkpoint import (collector_state, load_checkpoint, load_collector_state, rng_state, save_checkpoint,
                                     set_rng_state)
from mist_torchrl.evaluation import OraclePolicy, average_return, evaluate_episodes
from mist_torchrl.exploration import probing
from mist_torchrl.replay import replay_keys
from mist_torchrl.report import plot_active_fraction, plot_curve, plot_r2_matrix, r2_table, structure_report
from mist_torchrl.training import (
    CheckedOptimizationStepper,
    closing_env,
    compile_workarounds,
    seed_everything,
    write_json,
)

EVAL_SEED_OFFSET = 10_000
PROBING_SEED_OFFSET = 20_000


def explore_phase(cfg: DictConfig, env, frames: int, *, keep, device) -> tuple:
    """The probing phase of ``exploration.method`` on ``env`` (:func:`mist_torchrl.exploration.probing.explore`):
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
        library = probing.SkillLibrary("metra" if method == "mist" else method, obs_dim, env.action_spec,
                                       skill_dim=s.dim, every=s.every, **sac, **extra)
    elif method == "plan2explore":
        p = e.plan2explore
        library = probing.DisagreementExplorer(obs_dim, env.action_spec, members=p.members, ensemble_hidden=p.hidden,
                                               ensemble_depth=s.depth, **sac)
    if method == "mist":
        m = e.mist
        mist = {"probing_fraction": m.probing_fraction, "candidates": m.candidates, "keep_skills": m.keep,
                "factors": mist_probe_factors(cfg, env.base_env.spec_), "rollout_length": lengths["rollout_length"],
                "segment_length": m.segment_length, "segment_window": lengths["segment_window"],
                "scoring": m.scoring, "encoder_updates": m.encoder_updates,
                "scoring_split": probing.resolve_scoring_split(m.scoring_split, scoring=m.scoring,
                                                               num_envs=env.batch_size[0]),
                "scoring_encoder": probing.resolve_scoring_encoder(m.scoring_encoder, scoring=m.scoring,
                                                                   separability_weight=m.separability_weight)}
    t0 = time.perf_counter()
    data, stats = probing.explore(method, env, frames, frames_per_batch=cfg.collector.frames_per_batch,
                                  library=library, mist=mist, keep=keep, seed=cfg.seed)
    if "latent" in sac:
        stats["latent_world_model_updates"] = sac["latent"].updates
    stats["seconds"] = round(time.perf_counter() - t0, 2)
    stats["frames"] = data.frames
    if method == "mist":
        stats["resolved"] = {**lengths, "scoring": mist["scoring"], "scoring_encoder": mist["scoring_encoder"],
                             "scoring_split": mist["scoring_split"]}
    return data, stats


@hydra.main(version_base="1.3", config_path="config", config_name="config")
def main(cfg: DictConfig) -> None:
    run_job(cfg, validate=validate_config, train=train)


def train(cfg: DictConfig, run_dir: Path | None = None) -> dict:
    """One run (``run_dir``: default hydra's run folder); every env it builds is closed on the way out
    (``ParallelEnv`` worker processes included), error or not."""
    return in_run_folder(cfg, run_dir, _train)


def _train(cfg: DictConfig, envs: contextlib.ExitStack, run_dir: Path) -> dict:
    start = time.perf_counter()
    device = resolve_device(cfg)
    seed_everything(cfg.seed)

    def env(num_envs: int, seed: int, parts=None):
        return envs.enter_context(closing_env(build_env(cfg, num_envs=num_envs, seed=seed, parts=parts)))

    parts = build_agent(cfg, env(1, cfg.seed), device)
    # collector.workers > 1 or backend=ray: every worker builds its own envs (build_collector), none here
    train_env = None if distributed_collection(cfg) else env(cfg.collector.num_envs, cfg.seed, parts)
    eval_env = env(cfg.eval.episodes, cfg.seed + EVAL_SEED_OFFSET, parts)
    info = eval_env.suite_info
    episode_length = info.episode_length
    if cfg.replay_buffer.seq_len > episode_length:  # the sampler keeps sequences within one episode
        raise ConfigError(f"replay_buffer.seq_len={cfg.replay_buffer.seq_len} is longer than an episode of "
                          f"{info.suite}/{info.task} ({episode_length} steps); valid: 1..{episode_length}")
    eval_seed = cfg.seed + EVAL_SEED_OFFSET
    stored_keys = replay_keys(parts.loss)  # what the loss reads, less the recurrent state each sample starts from
    B, T = cfg.replay_buffer.batch_size, cfg.replay_buffer.seq_len

    optimizer = build_optimizer(cfg, parts)  # optim.foreach: ForeachDreamerV3Optimizer or TorchRL's
    # The stepper checks every loss term before the optimizer step: a NaN never reaches the weights
    # (eager only: inside a compiled step, optim.compile=true, the check is skipped).
    compile_step = cfg.optim.compile is True
    stepper = CheckedOptimizationStepper(
        parts.loss, optimizer, parts.target_updater, compile_train_step=compile_step, cudagraph=False
    )
    warmed = not compile_step
    if compile_step:
        compile_workarounds()
    else:  # networks / world_model / losses: parts compiled on their own, the step eager (false: nothing)
        compile_regions(cfg.optim.compile, parts.loss)
    schedule = DreamerV3UpdateRatio(cfg.optim.train_ratio / (B * T))
    replay_buffer = build_replay_buffer(cfg, obs_key=info.obs_key, episode_length=episode_length, run_dir=run_dir)
    counters = {"frames": 0, "updates": 0, "wall_time_s": 0.0, "sim_errors": 0}
    history: dict = {"frames": [], "eval_return": []}
    logger_state = None
    last_checkpoint = None
    state = None

    if cfg.resume is not None:
        last_checkpoint = resolve_checkpoint(cfg.resume)
        state = load_checkpoint(last_checkpoint, replay_buffer)
        parts.loss.load_state_dict(state["loss"])
        stepper.load_state_dict(state["stepper"])
        schedule.load_state_dict(state["schedule"])
        counters, history, logger_state = state["counters"], state["history"], state.get("logger")
        if state.get("collector") is None:  # fresh episodes after the resume: new trajectory ids (below)
            counters["traj_offset"] = counters.get("traj_next", 0)
        set_rng_state(state["rng"], train_env, reseed=cfg.seed + counters["frames"])
        stepper.updates, stepper.last_checkpoint = counters["updates"], last_checkpoint  # named by a NaN error
        print(f"resumed from {last_checkpoint} at {counters['frames']} frames, {counters['updates']} updates")
    logger = build_logger(cfg, run_dir, state_dict=logger_state)

    if "random_return" not in history:
        random_eval = evaluate_episodes(eval_env, None, max_steps=episode_length, seed=eval_seed)
        history["random_return"], history["random_success_rate"] = random_eval["return"], random_eval["success_rate"]
        # The oracle is the factored POMDP's scripted policy; simulator suites have none.
        history["oracle_return"] = (
            average_return(eval_env, OraclePolicy(eval_env.base_env), max_steps=episode_length, seed=eval_seed)
            if info.suite == "factored" else None
        )
    warmup_frames = first_update_frames(cfg)  # one trajectory of seq_len steps in some env row
    eval_every = cfg.eval.every or cfg.collector.total_frames
    ckpt_every = cfg.checkpoint.every
    ckpt_dir = Path(cfg.checkpoint.dir) if cfg.checkpoint.dir else run_dir / "checkpoints"
    next_eval = (counters["frames"] // eval_every + 1) * eval_every
    next_ckpt = (counters["frames"] // ckpt_every + 1) * ckpt_every if ckpt_every else None

    def evaluate() -> float:
        result = evaluate_episodes(eval_env, parts.policy, max_steps=episode_length, seed=eval_seed)
        value = result["return"]
        history["frames"].append(counters["frames"])
        history["eval_return"].append(value)
        if result["success_rate"] is not None:
            history.setdefault("eval_success_rate", []).append(result["success_rate"])
            history["eval_subtask_success"] = result["subtask_success"]
        if logger is not None:
            logger.log_scalar("eval/return", value, step=counters["frames"])
            if result["success_rate"] is not None:
                logger.log_scalar("eval/success_rate", result["success_rate"], step=counters["frames"])
        return value

    def checkpoint() -> Path:
        counters["wall_time_s"] += time.perf_counter() - start_segment[0]
        start_segment[0] = time.perf_counter()
        return save_checkpoint(
            ckpt_dir,
            state={
                "agent": parts.spec,  # rebuilds the networks without this config (mist_torchrl.agent.load_agent)
                "loss": parts.loss.state_dict(),
                "stepper": stepper.state_dict(),
                "schedule": schedule.state_dict(),
                "counters": dict(counters),
                "history": history,
                "rng": rng_state(train_env),
                # The episodes in flight, when the env can hand them over (the factored POMDP): a resumed run
                # then continues them and repeats the unbroken run's losses exactly.
                "collector": collector_state(collector, train_env),
                "logger": logger.state_dict() if logger is not None and hasattr(logger, "state_dict") else None,
                "config": OmegaConf.to_container(cfg, resolve=True),
            },
            replay_buffer=replay_buffer,
            keep=cfg.checkpoint.keep,
        )

    probing_frames = exploration_frames(cfg)
    if probing_frames and state is None:  # a resumed run has its probing phase in the replay buffer already
        # The probing phase (exploration.method): its batches go to the same buffer, [num_envs, time] rows
        # with trajectory ids numbered before every later one, and count in collector.total_frames.
        if info.obs_key != keys.OBSERVATION:
            raise ConfigError(f"exploration.method={cfg.exploration.method} reads the state observation; "
                              f"{info.suite}/{info.task} gives {info.obs_key!r} only")
        probe_env = env(cfg.collector.num_envs, cfg.seed + PROBING_SEED_OFFSET)
        data, stats = explore_phase(cfg, probe_env, probing_frames, keep=stored_keys, device=device)
        for batch in data.batches:
            replay_buffer.extend(batch)
        counters["frames"] = counters["probing_frames"] = data.frames
        counters["traj_offset"] = counters["traj_next"] = data.next_traj
        history["exploration"] = stats
    total = cfg.collector.total_frames

    def learn(updates: int):
        """``updates`` learner steps on replayed sequences; the mean of their scalar metrics (None for none),
        summed on the device: the host reads them once per collector batch, not once per update."""
        nonlocal warmed
        summed = None
        for _ in range(updates):
            if parts.structure is not None:
                parts.loss.structure_loss.set_progress(counters["frames"] / total)
            sample = replay_buffer.sample().reshape(B, T).to(device)
            sample.update(parts.sample_template(B, T, device))
            if not warmed:
                stepper.warmup(sample)  # optim.compile: compiles once, on the first real sample's schema
                warmed = True
            out = stepper.step(None, sample)
            counters["updates"] += 1
            scalars = out.select(*(k for k, v in out.items()
                                   if isinstance(v, torch.Tensor) and v.numel() == 1 and v.is_floating_point()))
            summed = scalars.clone() if summed is None else summed.add_(scalars)
        return None if summed is None else summed / updates

    metrics = None
    if counters.get("probing_frames") and counters["updates"] == 0 and counters["frames"] >= warmup_frames:
        # The updates a plain run takes from warmup_frames to here (the schedule's first call, then train_ratio):
        # the same update count for every exploration.method at one collector.total_frames.
        metrics = learn(schedule(warmup_frames) + schedule(counters["frames"]))
    start_segment = [start]
    pbar = tqdm(total=total, initial=min(counters["frames"], total), unit="frame", disable=not cfg.logger.progress,
                dynamic_ncols=True)
    collector = build_collector(cfg, train_env, parts.policy, device, frames_done=counters["frames"], parts=parts)
    if state is not None and state.get("collector") is not None:
        # Building the collector reset the envs: put back the random streams and the episodes in flight.
        set_rng_state(state["rng"], train_env, reseed=cfg.seed + counters["frames"])
        if not load_collector_state(collector, train_env, state["collector"]):
            counters["traj_offset"] = counters.get("traj_next", 0)
    try:
        for data in collector if counters["frames"] < total else []:
            # A collector resumed on fresh episodes numbers its trajectories from 0 again: shift them past every
            # stored one, or the sampler would join the first new episode of each env row to the last stored one.
            traj = data.get(("collector", "traj_ids")) + counters.setdefault("traj_offset", 0)
            data.set(("collector", "traj_ids"), traj)
            counters["traj_next"] = max(counters.get("traj_next", 0), int(traj.max()) + 1)
            replay_buffer.extend(data.select(*stored_keys))  # [num_envs, time]
            counters["frames"] += data.numel()
            if ("next", keys.SIM_ERROR) in data.keys(True):
                errors = int(data["next", keys.SIM_ERROR].sum())
                counters["sim_errors"] = counters.get("sim_errors", 0) + errors
                if errors and logger is not None:
                    logger.log_scalar("train/sim_errors", counters["sim_errors"], step=counters["frames"])
            if counters["frames"] >= warmup_frames:
                step_metrics = learn(schedule(counters["frames"]))
                metrics = step_metrics if step_metrics is not None else metrics
            if metrics is not None and "mist_active_fraction" in metrics.keys():
                history.setdefault("gate_frames", []).append(counters["frames"])
                history.setdefault("active_fraction", []).append(metrics["mist_active_fraction"].item())
            if metrics is not None:  # the batch's mean losses, once per collector batch (checkpointed with the run)
                trace = history.setdefault("loss_trace", {"frames": []})
                trace["frames"].append(counters["frames"])
                for key, value in metrics.items():
                    if isinstance(key, str) and key.startswith("loss_") and value.numel() == 1:
                        trace.setdefault(key, []).append(value.item())
            if counters["frames"] >= next_eval or counters["frames"] >= total:
                evaluate()
                next_eval += eval_every
            if next_ckpt is not None and counters["frames"] >= next_ckpt:
                last_checkpoint = stepper.last_checkpoint = checkpoint()
                next_ckpt += ckpt_every
            if logger is not None:
                logger.log_scalar("train/reward", data["next", "reward"].mean().item(), step=counters["frames"])
            if logger is not None and metrics is not None:
                for key, value in metrics.items():
                    if isinstance(key, str) and value.numel() == 1:
                        logger.log_scalar(f"train/{key}", value.item(), step=counters["frames"])
            elapsed = counters["wall_time_s"] + time.perf_counter() - start_segment[0]
            postfix = {"fps": f"{counters['frames'] / max(elapsed, 1e-6):.0f}", "upd": counters["updates"]}
            if metrics is not None:
                postfix.update(reco=f"{metrics['loss_model_reco'].item():.2f}",
                               rew=f"{metrics['loss_model_reward'].item():.3f}",
                               actor=f"{metrics['loss_actor'].item():.3f}")
            if history["eval_return"]:
                postfix["eval"] = f"{history['eval_return'][-1]:.1f}"
            pbar.set_postfix(postfix, refresh=False)
            pbar.update(data.numel())
            if counters["frames"] >= total:
                break
    finally:
        collector.shutdown()
        pbar.close()
    if not history["eval_return"] or history["frames"][-1] != counters["frames"]:
        evaluate()
    if ckpt_every and not (ckpt_dir / f"frames_{counters['frames']:09d}" / "state.pt").is_file():
        last_checkpoint = checkpoint()
    counters["wall_time_s"] += time.perf_counter() - start_segment[0]

    report = {}
    if cfg.eval.probe_episodes:
        # The factored POMDP batches all probe episodes at once; a simulator suite runs them in rounds of
        # collector.num_envs envs (each simulator env costs memory and start-up time).
        per_round = cfg.eval.probe_episodes if info.suite == "factored" else min(cfg.eval.probe_episodes,
                                                                                 cfg.collector.num_envs)
        report = structure_report(parts, lambda n: env(n, eval_seed + 1, parts), episodes=cfg.eval.probe_episodes,
                                  per_round=per_round, steps=episode_length, seed=cfg.seed, device=device)
        plot_r2_matrix(run_dir / "r2_matrix.png", report["r2_rows"], info.mist_factors or ())
    factor_r2_full, factor_r2_masked = report.get("factor_r2_full"), report.get("factor_r2_masked")
    kept, mask_f1, active_dims = report.get("kept_factors"), report.get("mask_f1"), report.get("mask_active_dims")
    r2_rows = report.get("r2_rows", {})
    if history.get("active_fraction"):
        plot_active_fraction(run_dir / "active_gates.png", history)

    eval_return, random_return, oracle_return = (
        history["eval_return"][-1], history["random_return"], history["oracle_return"]
    )
    span = oracle_return - random_return if oracle_return is not None else None
    success_rate = history["eval_success_rate"][-1] if history.get("eval_success_rate") else None
    subtask = history.get("eval_subtask_success")
    result = {
        "env": cfg.env.name,
        "task": cfg.env.task if cfg.env.spec is None else str(cfg.env.spec),
        "seed": cfg.seed,
        "frames": counters["frames"],
        "updates": counters["updates"],
        "eval_return": eval_return,
        "random_return": random_return,
        "oracle_return": oracle_return,
        "normalized_return": (eval_return - random_return) / span if span else None,
        "oracle_note": None if oracle_return is not None else f"no oracle policy for suite {info.suite!r}",
        "success_rate": success_rate,
        "random_success_rate": history.get("random_success_rate"),
        "subtask_success": dict(zip(info.subtasks, subtask)) if subtask is not None and info.subtasks else None,
        "sim_errors": counters.get("sim_errors", 0),
        "wall_time_s": round(counters["wall_time_s"], 2),
        "final_losses": ({k: float(v.float().mean()) for k, v in metrics.items()
                          if isinstance(k, str) and k.startswith("loss_")} if metrics is not None else None),
        "mist_factors": list(info.mist_factors) if info.mist_factors is not None else None,
        "mist_factors_note": None if info.mist_factors is not None else "the true MIST set is known for the "
                             "factored POMDP only; mask_f1 is null",
        "instruction": info.instruction or None,
        "kept_factors": kept,
        "mask_f1": mask_f1,
        "factor_r2_masked": factor_r2_masked,
        "factor_r2_full": factor_r2_full,
        "mask_active_dims": active_dims,
        "mist": OmegaConf.to_container(cfg.mist) if cfg.mist.enabled else None,
        "latent_dims": parts.state_dim + parts.belief_dim,
        "independent_blocks": cfg.networks.independent_blocks,
        "task_dims": list(parts.task_dims) if parts.task_dims else None,
        "mist_descriptor": (("task" if task_descriptor_in_use(cfg) else "reward") if cfg.mist.enabled else None),
        "r2_rows": r2_rows,
        "eval_curve": {"frames": history["frames"], "eval_return": history["eval_return"]},
        "loss_curve": history.get("loss_trace"),
        "checkpoint": str(last_checkpoint) if last_checkpoint else None,
        "exploration": cfg.exploration.method,
        "probing_frames": counters.get("probing_frames", 0),
        "probing_stats": history.get("exploration"),
        "replay_frames": len(replay_buffer),
    }
    plot_curve(run_dir / "eval_return.png", history, {"random": random_return, "oracle": oracle_return})
    if cfg.eval.out:
        write_json(cfg.eval.out, result)
    def fmt(value) -> str:
        return f"{value:9.2f}" if value is not None else "      n/a"

    print(
        f"\n{cfg.env.name}/{result['task']}  seed {cfg.seed}  {counters['frames']} frames  "
        f"{counters['updates']} updates  {result['wall_time_s']:.0f} s\n"
        f"  eval return    {fmt(eval_return)}\n"
        f"  random policy  {fmt(random_return)}\n"
        f"  oracle policy  {fmt(oracle_return)}{'' if oracle_return is not None else '   (' + result['oracle_note'] + ')'}\n"
        f"  normalized     {fmt(result['normalized_return'])}   (0 = random, 1 = oracle)\n"
        + (f"  success rate   {fmt(success_rate)}   (random {fmt(result['random_success_rate']).strip()})\n"
           if success_rate is not None else "")
        + (f"  subtasks       {result['subtask_success']}\n" if result["subtask_success"] else "")
        + (f"  sim errors     {result['sim_errors']:9d}   (episodes reset after a simulator failure)\n"
           if result["sim_errors"] else "")
        + f"  true MIST set  {', '.join(info.mist_factors) if info.mist_factors is not None else 'unknown'}\n"
        + r2_table(factor_r2_full, factor_r2_masked, info.mist_factors, kept, mask_f1, active_dims,
                   parts.state_dim + parts.belief_dim, episodes=cfg.eval.probe_episodes)
        + f"  run folder     {run_dir}  (eval_return.png{', ' + str(Path(cfg.eval.out)) if cfg.eval.out else ''})"
    )
    if logger is not None and hasattr(logger, "experiment") and cfg.logger.backend == "wandb":
        logger.experiment.finish()
    return result


if __name__ == "__main__":
    run_cli(sys.argv[1:])
    main()
