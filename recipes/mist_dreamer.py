"""Train DreamerV3 (and, as switches, MIST-WM) with TorchRL on any supported suite.

    python recipes/mist_dreamer.py                       # built-in factored POMDP, CPU, minutes
    python recipes/mist_dreamer.py preset=debug          # tiny sizes, < 1 minute
    python recipes/mist_dreamer.py env.task=pixels collector.total_frames=100000 device=cuda
    python recipes/mist_dreamer.py checkpoint.every=10000
    python recipes/mist_dreamer.py resume=runs/<date>/<time>/checkpoints
    python recipes/mist_dreamer.py sequence.tasks=[pair_reach,pair_lamp]   # a task sequence (task_sequence.py)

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
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from config_checks import ConfigError, in_run_folder, resolve_checkpoint, resolve_device, run_cli, run_job
from dreamer_builders import (
    build_agent,
    build_collector,
    build_env,
    build_logger,
    build_optimizer,
    build_replay_buffer,
    distributed_collection,
    dreamer_result,
    dreamer_summary,
)
from dreamer_config import validate_config
from dreamer_config import warmup_frames as first_update_frames
from exploration_config import exploration_frames, explore_phase
from task_sequence import train_sequence

from mist_torchrl import keys
from mist_torchrl.evaluation import (
    OraclePolicy,
    average_return,
    evaluate_episodes,
    plot_active_fraction,
    plot_curve,
    plot_r2_matrix,
    structure_report,
    write_json,
)
from mist_torchrl.training import (
    DreamerLearner,
    RunRecord,
    closing_env,
    collector_state,
    load_checkpoint,
    load_collector_state,
    replay_keys,
    rng_state,
    save_checkpoint,
    seed_everything,
    set_rng_state,
)

EVAL_SEED_OFFSET = 10_000
PROBING_SEED_OFFSET = 20_000


@hydra.main(version_base="1.3", config_path="config", config_name="config")
def main(cfg: DictConfig) -> None:
    run_job(cfg, validate=validate_config, train=train)


def train(cfg: DictConfig, run_dir: Path | None = None) -> dict:
    """One run (``run_dir``: default hydra's run folder), or with ``sequence.tasks`` one run per task
    (``task_sequence.py``); every env it builds is closed on the way out (``ParallelEnv`` worker processes
    included), error or not."""
    if cfg.sequence.tasks:
        return in_run_folder(cfg, run_dir, lambda c, envs, d: train_sequence(
            c, envs, d, train_task=_train, build_optimizer=build_optimizer, build_env=build_env,
            probe_task=_probe_task, device=resolve_device(c)))
    return in_run_folder(cfg, run_dir, _train)


def _probe_task(cfg: DictConfig, parts, run_dir: Path) -> dict:
    """The structure report of ``parts`` on task ``cfg``'s env, on the probe episodes of that task's own report
    (the same seed), its R^2 plot in ``run_dir``: what a sequence reads an earlier task's mask with."""
    with contextlib.ExitStack() as envs:
        def env(num_envs: int, seed: int):
            return envs.enter_context(closing_env(build_env(cfg, num_envs=num_envs, seed=seed, parts=parts)))

        info = env(1, cfg.seed).suite_info
        return probe_structure(cfg, parts, lambda n: env(n, cfg.seed + EVAL_SEED_OFFSET + 1), info=info,
                               run_dir=run_dir, device=resolve_device(cfg))


def _train(cfg: DictConfig, envs: contextlib.ExitStack, run_dir: Path, *, start=None, handoff=None) -> dict:
    """One task. ``start``: the agent to begin from (a :class:`~mist_torchrl.world_model.Growth`: parts and their
    optimizer), else a fresh one; ``handoff`` (a dict): receives the trained ``parts``, ``optimizer`` and
    ``replay_buffer`` (a task sequence goes on from them)."""
    record = RunRecord()
    device = resolve_device(cfg)
    seed_everything(cfg.seed)

    def env(num_envs: int, seed: int, parts=None):
        return envs.enter_context(closing_env(build_env(cfg, num_envs=num_envs, seed=seed, parts=parts)))

    parts = start.parts if start is not None else build_agent(cfg, env(1, cfg.seed), device)
    # collector.workers > 1 or backend=ray: every worker builds its own envs (build_collector), none here
    train_env = None if distributed_collection(cfg) else env(cfg.collector.num_envs, cfg.seed, parts)
    eval_seed = cfg.seed + EVAL_SEED_OFFSET
    eval_env = env(cfg.eval.episodes, eval_seed, parts)
    info = eval_env.suite_info
    episode_length = info.episode_length
    if cfg.replay_buffer.seq_len > episode_length:  # the sampler keeps sequences within one episode
        raise ConfigError(f"replay_buffer.seq_len={cfg.replay_buffer.seq_len} is longer than an episode of "
                          f"{info.suite}/{info.task} ({episode_length} steps); valid: 1..{episode_length}")
    stored_keys = replay_keys(parts.loss)  # what the loss reads, less the recurrent state each sample starts from
    replay_buffer = build_replay_buffer(cfg, obs_key=info.obs_key, episode_length=episode_length, run_dir=run_dir)
    # The stepper checks every loss term before the optimizer step: a NaN never reaches the weights (eager only).
    optimizer = start.optimizer if start is not None and start.optimizer is not None else build_optimizer(cfg, parts)
    learner = DreamerLearner(parts=parts, optimizer=optimizer, replay_buffer=replay_buffer,
                             batch_size=cfg.replay_buffer.batch_size, seq_len=cfg.replay_buffer.seq_len,
                             train_ratio=cfg.optim.train_ratio, total_frames=cfg.collector.total_frames,
                             compile=cfg.optim.compile, device=device)
    state, last_checkpoint = resume(cfg, record, learner, replay_buffer, train_env)
    counters, history = record.counters, record.history
    logger = build_logger(cfg, run_dir, state_dict=state.get("logger") if state else None)
    if "random_return" not in history:
        reference_returns(history, eval_env, max_steps=episode_length, seed=eval_seed)
    total, warmup = cfg.collector.total_frames, first_update_frames(cfg)
    eval_every, ckpt_every = cfg.eval.every or total, cfg.checkpoint.every
    ckpt_dir = Path(cfg.checkpoint.dir) if cfg.checkpoint.dir else run_dir / "checkpoints"
    next_eval = (counters["frames"] // eval_every + 1) * eval_every
    next_ckpt = (counters["frames"] // ckpt_every + 1) * ckpt_every if ckpt_every else None

    def evaluate() -> None:
        result = evaluate_episodes(eval_env, parts.policy, max_steps=episode_length, seed=eval_seed)
        record.record_eval(result)
        log(logger, {"eval/return": result["return"], "eval/success_rate": result["success_rate"]}, counters["frames"])

    def checkpoint() -> Path:
        record.wall_time()
        # "agent" rebuilds the networks without this config (mist_torchrl.agent.load_agent). "collector": the
        # episodes in flight, when the env can hand them over (the factored POMDP): a resumed run continues them.
        return save_checkpoint(ckpt_dir, state={
            "agent": parts.spec, **learner.state_dict(), **record.state_dict(), "rng": rng_state(train_env),
            "collector": collector_state(collector, train_env),
            "logger": logger.state_dict() if logger is not None and hasattr(logger, "state_dict") else None,
            "config": OmegaConf.to_container(cfg, resolve=True)}, replay_buffer=replay_buffer, keep=cfg.checkpoint.keep)

    if exploration_frames(cfg) and state is None:  # a resumed run has its probing phase in the replay buffer already
        probing_phase(cfg, env(cfg.collector.num_envs, cfg.seed + PROBING_SEED_OFFSET), record, replay_buffer,
                      keep=stored_keys, device=device)
    metrics = None
    if counters.get("probing_frames") and learner.updates == 0 and counters["frames"] >= warmup:
        # The updates a plain run takes from warmup_frames to here (the schedule's first call, then train_ratio):
        # the same update count for every exploration.method at one collector.total_frames.
        metrics = learner.learn_updates(learner.schedule(warmup) + learner.schedule(counters["frames"]),
                                        frames=counters["frames"])
        counters["updates"] = learner.updates
    pbar = tqdm(total=total, initial=min(counters["frames"], total), unit="frame", disable=not cfg.logger.progress,
                dynamic_ncols=True)
    collector = build_collector(cfg, train_env, parts.policy, device, frames_done=counters["frames"], parts=parts)
    if state is not None and state.get("collector") is not None:
        # Building the collector reset the envs: put back the random streams and the episodes in flight.
        set_rng_state(state["rng"], train_env, reseed=cfg.seed + counters["frames"])
        if not load_collector_state(collector, train_env, state["collector"]):
            record.fresh_episodes()
    try:
        for data in collector if counters["frames"] < total else []:
            replay_buffer.extend(record.renumber(data).select(*stored_keys))  # [num_envs, time]
            if counters["frames"] >= warmup:
                step_metrics = learner.learn(counters["frames"])
                metrics = step_metrics if step_metrics is not None else metrics
                counters["updates"] = learner.updates
            if metrics is not None:  # the batch's mean losses, once per collector batch (checkpointed with the run)
                record.record_metrics(metrics)
            if counters["frames"] >= next_eval or counters["frames"] >= total:
                evaluate()
                next_eval += eval_every
            if next_ckpt is not None and counters["frames"] >= next_ckpt:
                last_checkpoint = learner.stepper.last_checkpoint = checkpoint()
                next_ckpt += ckpt_every
            log(logger, {"train/reward": data["next", "reward"].mean().item(),
                         "train/sim_errors": counters["sim_errors"] or None,
                         **({f"train/{k}": v.item() for k, v in metrics.items()
                             if isinstance(k, str) and v.numel() == 1} if metrics is not None else {})},
                counters["frames"])
            pbar.set_postfix(progress(record, metrics), refresh=False)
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
    record.wall_time()
    report = probe_structure(cfg, parts, lambda n: env(n, eval_seed + 1, parts), info=info, run_dir=run_dir,
                             device=device)
    if history.get("active_fraction"):
        plot_active_fraction(run_dir / "active_gates.png", history)
    result = dreamer_result(cfg, record, info=info, parts=parts, report=report, metrics=metrics,
                            checkpoint=last_checkpoint, replay_frames=len(replay_buffer))
    plot_curve(run_dir / "eval_return.png", history, {"random": result["random_return"],
                                                      "oracle": result["oracle_return"]})
    if cfg.eval.out:
        write_json(cfg.eval.out, result)
    print(dreamer_summary(cfg, result, info=info, run_dir=run_dir))
    if logger is not None and hasattr(logger, "experiment") and cfg.logger.backend == "wandb":
        logger.experiment.finish()
    if handoff is not None:
        handoff.update(parts=parts, optimizer=optimizer, replay_buffer=replay_buffer)
    return result


def resume(cfg: DictConfig, record: RunRecord, learner: DreamerLearner, replay_buffer, train_env):
    """``cfg.resume``'s checkpoint into the record, the learner, the replay buffer and the envs' random streams:
    ``(state, checkpoint path)``, or ``(None, None)`` for a fresh run."""
    if cfg.resume is None:
        return None, None
    last_checkpoint = resolve_checkpoint(cfg.resume)
    state = load_checkpoint(last_checkpoint, replay_buffer)
    record.counters, record.history = state["counters"], state["history"]
    learner.load_state_dict(state, updates=record.counters["updates"], last_checkpoint=last_checkpoint)
    if state.get("collector") is None:  # fresh episodes after the resume: new trajectory ids
        record.fresh_episodes()
    set_rng_state(state["rng"], train_env, reseed=cfg.seed + record.counters["frames"])
    print(f"resumed from {last_checkpoint} at {record.counters['frames']} frames, {learner.updates} updates")
    return state, last_checkpoint


def reference_returns(history: dict, eval_env, *, max_steps: int, seed: int) -> None:
    """The random policy's return and success rate on the evaluation episodes, and the oracle's (the factored
    POMDP's scripted policy; simulator suites have none: ``None``), into ``history``."""
    random_eval = evaluate_episodes(eval_env, None, max_steps=max_steps, seed=seed)
    history["random_return"], history["random_success_rate"] = random_eval["return"], random_eval["success_rate"]
    history["oracle_return"] = (
        average_return(eval_env, OraclePolicy(eval_env.base_env), max_steps=max_steps, seed=seed)
        if eval_env.suite_info.suite == "factored" else None
    )


def probing_phase(cfg: DictConfig, probe_env, record: RunRecord, replay_buffer, *, keep, device) -> None:
    """The probing phase (``exploration.method``): its batches go to the run's replay buffer as ``[num_envs, time]``
    rows with trajectory ids numbered before every later one, and count in ``collector.total_frames``."""
    info = probe_env.suite_info
    if info.obs_key != keys.OBSERVATION:
        raise ConfigError(f"exploration.method={cfg.exploration.method} reads the state observation; "
                          f"{info.suite}/{info.task} gives {info.obs_key!r} only")
    data, stats = explore_phase(cfg, probe_env, exploration_frames(cfg), keep=keep, device=device)
    for batch in data.batches:
        replay_buffer.extend(batch)
    counters = record.counters
    counters["frames"] = counters["probing_frames"] = data.frames
    counters["traj_offset"] = counters["traj_next"] = data.next_traj
    record.history["exploration"] = stats


def probe_structure(cfg: DictConfig, parts, make_env, *, info, run_dir: Path, device) -> dict:
    """The structure report on ``eval.probe_episodes`` fresh episodes (``{}`` when 0), with its R^2 plot. The
    factored POMDP batches all probe episodes at once; a simulator suite runs them in rounds of
    ``collector.num_envs`` envs (each simulator env costs memory and start-up time)."""
    episodes = cfg.eval.probe_episodes
    if not episodes:
        return {}
    per_round = episodes if info.suite == "factored" else min(episodes, cfg.collector.num_envs)
    report = structure_report(parts, make_env, episodes=episodes, per_round=per_round, steps=info.episode_length,
                              seed=cfg.seed, device=device, probe_steps=cfg.eval.probe_steps)
    plot_r2_matrix(run_dir / "r2_matrix.png", report["r2_rows"], info.mist_factors or ())
    return report


def log(logger, scalars: dict, step: int) -> None:
    """Log every scalar that is not ``None`` (``logger`` ``None``: nothing)."""
    if logger is not None:
        for key, value in scalars.items():
            if value is not None:
                logger.log_scalar(key, value, step=step)


def progress(record: RunRecord, metrics) -> dict:
    """The progress bar's postfix: frames/s, updates, the latest losses and eval return."""
    c, h = record.counters, record.history
    postfix = {"fps": f"{c['frames'] / max(record.elapsed(), 1e-6):.0f}", "upd": c["updates"]}
    if metrics is not None:
        postfix.update(reco=f"{metrics['loss_model_reco'].item():.2f}", rew=f"{metrics['loss_model_reward'].item():.3f}",
                       actor=f"{metrics['loss_actor'].item():.3f}")
    if h["eval_return"]:
        postfix["eval"] = f"{h['eval_return'][-1]:.1f}"
    return postfix


if __name__ == "__main__":
    run_cli(sys.argv[1:], validate=validate_config)
    main()
