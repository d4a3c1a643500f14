"""``mist_dreamer.py``'s config as library calls: env factory, agent, optimizer, replay buffer, collector, logger,
and the run's result."""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.data import ReplayBuffer

from mist_torchrl import keys
from mist_torchrl.agent import agent_spec as make_agent_spec
from mist_torchrl.agent import make_agent
from mist_torchrl.envs import (
    EnvFactory,
)
from mist_torchrl.envs.spec import statistic_names
from mist_torchrl.evaluation import format_summary, normalized_return, r2_table
from mist_torchrl.evaluation.report import STATISTIC_NOTE, statistic_table
from mist_torchrl.training import (
    TRACED,
    RunRecord,
    make_collector,
    make_dreamer_optimizer,
    make_logger,
    sequence_replay_buffer,
)
from mist_torchrl.world_model.latents import latent_spec

_COMMON_ENV_KEYS = {"name", "task", "spec", "from_pixels", "action_repeat", "max_episode_steps", "parallel", "batched",
                    "render", "distractors", "task_descriptor"}


def distributed_collection(cfg: DictConfig) -> bool:
    """Whether the recipe collects in worker processes (``collector.workers > 1`` or ``collector.backend=ray``)
    rather than with one ``Collector`` in the learner's process (the default)."""
    return cfg.collector.workers > 1 or cfg.collector.backend == "ray"


def env_factory(cfg: DictConfig) -> EnvFactory:
    """The :class:`~mist_torchrl.envs.EnvFactory` of ``cfg.env`` (picklable: collector workers build their own envs)."""
    e = cfg.env
    distractors = OmegaConf.to_container(e.distractors)
    if e.name == "factored":
        return EnvFactory(suite="factored", task=e.task, spec=None if e.spec is None else str(e.spec),
                          distractors=distractors)
    env_kwargs = {"from_pixels": e.from_pixels, "action_repeat": e.action_repeat, "render": OmegaConf.to_container(e.render),
                      "max_episode_steps": e.max_episode_steps, "parallel": e.parallel,
                      "batched": e.get("batched", False) and not e.parallel,
                      "suite_kwargs": {k: v for k, v in OmegaConf.to_container(e).items() if k not in _COMMON_ENV_KEYS}}
    return EnvFactory(suite=e.name, task=e.task, env_kwargs=env_kwargs, distractors=distractors,
                      task_descriptor=e.task_descriptor)


def build_env(cfg: DictConfig, *, num_envs: int, seed: int, parts=None):
    """The suite's batched env of ``cfg.env`` (:func:`env_factory`), with the recurrent primer of ``parts``."""
    dims = {} if parts is None else {"state_dim": parts.state_dim, "belief_dim": parts.belief_dim}
    return env_factory(cfg)(num_envs=num_envs, seed=seed, **dims)


def task_descriptor_in_use(cfg: DictConfig) -> bool:
    """Whether MINE's task descriptor g is the env's encoded instruction (else: the reward, the paper's fallback)."""
    has_task = OmegaConf.select(cfg, "env.task_descriptor", default="none") not in (None, "none")
    return cfg.mist.descriptor == "task" or (cfg.mist.descriptor == "auto" and has_task)


def agent_spec(cfg: DictConfig, env) -> dict:
    """The agent spec (:func:`mist_torchrl.agent.agent_spec`) of this config on ``env``: what checkpoints store."""
    n, m, lo = cfg.networks, cfg.mist, cfg.loss
    dreamer = {key: n[key] for key in ("hidden_dim", "rnn_hidden_dim", "num_categoricals", "num_classes",
                                       "obs_embed_dim", "mlp_layers", "num_blocks", "independent_blocks", "cnn_depth",
                                       "policy_min_std", "policy_max_std")}
    dreamer.update({key: lo[key] for key in ("imagination_horizon", "gamma", "lmbda", "free_bits", "entropy_bonus",
                                             "replay_value_loss_weight", "slow_critic_tau")})
    latent = m.get("latent", "stock")  # the stock spec stays as it was (checkpoints, figures)
    dreamer.update(latent_spec(latent, OmegaConf.to_container(m[latent]) if m.get(latent) else {}))
    if not m.enabled:
        return make_agent_spec(env, dreamer=dreamer)
    structure = {"cover": m.cover, "use_mask": m.mask, "mine_hidden": m.mine_hidden, "gate": m.gate,
                     "masked_dynamics": m.sufficiency_horizon > 1}
    loss = {"use_task": task_descriptor_in_use(cfg), "lambda_sufficiency": m.sufficiency, "mi_weight_end": m.mi_weight,
                "sparsity_end": m.sparsity, "schedule_start": m.schedule_start, "schedule_end": m.schedule_end,
                "sufficiency_horizon": m.sufficiency_horizon}
    if m.get("adversary", 0.0):  # the stock spec stays as it was without it
        structure["reward_adversary"] = True
        loss["adversary_weight"] = float(m.adversary)
    return make_agent_spec(env, dreamer=dreamer, structure=structure, structure_loss=loss)


def build_agent(cfg: DictConfig, env, device: torch.device):
    return make_agent(agent_spec(cfg, env), device=device)


def plain_world_model_config(cfg: DictConfig) -> DictConfig:
    """The subset of ``mist_dreamer``'s config that :func:`build_agent` reads, for a plain DreamerV3 world model
    (MIST off) of ``cfg.networks`` / ``cfg.loss``: the probing table's world model, and an explorer's with
    ``skills.input=latent``."""
    return OmegaConf.create({
        "networks": OmegaConf.to_container(cfg.networks), "loss": OmegaConf.to_container(cfg.loss),
        "mist": {"enabled": False},
    })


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


def build_optimizer(cfg: DictConfig, parts, optimizer_class=None) -> torch.optim.Optimizer:
    """The learner's DreamerV3 optimizer (:func:`~mist_torchrl.training.make_dreamer_optimizer`): the world model at
    ``optim.model_lr``, the structure at ``mist.lr``, actor and value at ``optim.lr``; ``optim.foreach`` picks
    :class:`~mist_torchrl.training.ForeachDreamerV3Optimizer` over TorchRL's ``DreamerV3Optimizer``."""
    o = cfg.optim
    return make_dreamer_optimizer(parts.loss, model_lr=o.model_lr, lr=o.lr, structure=parts.structure,
                                  structure_lr=cfg.mist.lr, agc=o.agc, warmup_steps=o.warmup_steps, foreach=o.foreach,
                                  optimizer_class=optimizer_class)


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


def build_collector(cfg: DictConfig, env, policy, device: torch.device, *, frames_done: int, parts=None):
    """The recipe's collector over ``policy`` (:func:`~mist_torchrl.training.make_collector`): one TorchRL
    ``Collector`` over ``env`` (``collector.workers=1``, ``backend=local``), else ``collector.workers`` processes
    that build their own envs from :func:`env_factory` (``parts``: the recurrent-state sizes). A resumed run
    (``frames_done > 0``) collects the frames left and re-seeds the workers' envs with ``seed + frames_done``."""
    c = cfg.collector
    remaining = c.total_frames - frames_done
    workers = {}
    if distributed_collection(cfg):
        workers = {"factory": env_factory(cfg), "num_envs": c.num_envs, "workers": c.workers, "backend": c.backend,
                       "ray_address": c.ray_address, "seed": cfg.seed + frames_done if frames_done else cfg.seed,
                       "state_dim": parts.state_dim, "belief_dim": parts.belief_dim}
    return make_collector(policy, device=device, env=env, frames_per_batch=c.frames_per_batch,
                          total_frames=max(remaining, c.frames_per_batch),
                          init_random_frames=max(0, c.init_random_frames - frames_done),
                          compile_policy=OmegaConf.select(cfg, "collector.compile_policy", default=False), **workers)


def build_logger(cfg: DictConfig, run_dir: Path, state_dict=None):
    """``logger.*`` as TorchRL's logger (:func:`~mist_torchrl.training.make_logger`), ``None`` for ``none``."""
    lg = cfg.logger
    return make_logger(lg.backend, run_dir=run_dir, exp_name=lg.exp_name or f"{cfg.env.name}-{cfg.env.task}-seed{cfg.seed}",
                       wandb_mode=lg.wandb_mode, project=lg.project, state_dict=state_dict)


def dreamer_result(cfg: DictConfig, record: RunRecord, *, info, parts, report: dict, metrics, checkpoint,
                   replay_frames: int) -> dict:
    """The run's result JSON (``eval.out``): returns, references, structure probes, curves."""
    c, h = record.counters, record.history
    eval_return, random_return, oracle_return = h["eval_return"][-1], h["random_return"], h["oracle_return"]
    subtask = h.get("eval_subtask_success")
    return {
        "env": cfg.env.name, "task": cfg.env.task if cfg.env.spec is None else str(cfg.env.spec), "seed": cfg.seed,
        "frames": c["frames"], "updates": c["updates"],
        "eval_return": eval_return, "random_return": random_return, "oracle_return": oracle_return,
        "normalized_return": normalized_return(eval_return, random_return, oracle_return),
        "oracle_note": None if oracle_return is not None else f"no oracle policy for suite {info.suite!r}",
        "success_rate": h["eval_success_rate"][-1] if h.get("eval_success_rate") else None,
        "random_success_rate": h.get("random_success_rate"),
        "subtask_success": dict(zip(info.subtasks, subtask)) if subtask is not None and info.subtasks else None,
        "sim_errors": c.get("sim_errors", 0), "wall_time_s": round(c["wall_time_s"], 2),
        "final_losses": ({k: float(v.float().mean()) for k, v in metrics.items()
                          if isinstance(k, str) and k.startswith(TRACED)} if metrics is not None else None),
        "mist_factors": list(info.mist_factors) if info.mist_factors is not None else None,
        "mist_factors_note": None if info.mist_factors is not None else "the true MIST set is known for the "
                             "factored POMDP only; mask_f1 is null",
        "instruction": info.instruction or None,
        "kept_factors": report.get("kept_factors"), "mask_f1": report.get("mask_f1"),
        "factor_r2_masked": report.get("factor_r2_masked"), "factor_r2_full": report.get("factor_r2_full"),
        "factor_r2_parts": report.get("factor_r2_parts"), "counterfactual": report.get("counterfactual"),
        "mask_active_dims": report.get("mask_active_dims"),
        "reward_statistic": (list(statistic_names(info.reward_statistic)) if info.reward_statistic is not None
                             else None),
        "statistic_r2": report.get("statistic_r2"), "statistic_r2_full": report.get("statistic_r2_full"),
        "statistic_note": None if info.reward_statistic is not None else STATISTIC_NOTE,
        "mist": OmegaConf.to_container(cfg.mist) if cfg.mist.enabled else None,
        "latent_dims": parts.state_dim + parts.belief_dim,
        "independent_blocks": cfg.networks.independent_blocks,
        "mist_descriptor": (("task" if task_descriptor_in_use(cfg) else "reward") if cfg.mist.enabled else None),
        "r2_rows": report.get("r2_rows", {}),
        "eval_curve": {"frames": h["frames"], "eval_return": h["eval_return"]},
        "loss_curve": h.get("loss_trace"),
        "checkpoint": str(checkpoint) if checkpoint else None,
        "exploration": cfg.exploration.method, "probing_frames": c.get("probing_frames", 0),
        "probing_stats": h.get("exploration"), "replay_frames": replay_frames,
    }


def dreamer_summary(cfg: DictConfig, result: dict, *, info, run_dir: Path) -> str:
    """The summary printed at the end of a run: returns, then the structure's probe table."""
    title = (f"{cfg.env.name}/{result['task']}  seed {cfg.seed}  {result['frames']} frames  {result['updates']} "
             f"updates  {result['wall_time_s']:.0f} s")
    mist = info.mist_factors
    out = f"  run folder     {run_dir}  (eval_return.png{', ' + str(Path(cfg.eval.out)) if cfg.eval.out else ''})"
    extra = ((f"  subtasks       {result['subtask_success']}\n" if result["subtask_success"] else "")
             + (f"  sim errors     {result['sim_errors']:9d}   (episodes reset after a simulator failure)\n"
                if result["sim_errors"] else "")
             + f"  true MIST set  {', '.join(mist) if mist is not None else 'unknown'}\n"
             + r2_table(result["factor_r2_full"], result["factor_r2_masked"], mist, result["kept_factors"],
                        result["mask_f1"], result["mask_active_dims"], result["latent_dims"],
                        episodes=cfg.eval.probe_episodes)
             + statistic_table(result["statistic_r2"], result["statistic_r2_full"]) + out)
    return format_summary(title, result, extra=extra)
