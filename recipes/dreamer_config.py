"""The config checks of ``mist_dreamer.py``: every value it reads, before any compute."""

from __future__ import annotations

from pathlib import Path

import torch
from config_checks import (
    ConfigError,
    check_writable_file,
    library_check,
    need,
    number,
    positive_int,
    resolve_checkpoint,
)
from dreamer_builders import distributed_collection
from exploration_config import validate_exploration
from omegaconf import DictConfig, OmegaConf

from mist_torchrl.arguments import check_choice
from mist_torchrl.envs import (
    SUITES,
    MissingDependencyError,
    SpecError,
    builtin_specs,
    canonical_task,
    load_spec,
    suite_tasks,
)
from mist_torchrl.envs.factory import DESCRIPTORS
from mist_torchrl.structure.mask import COVERS, GATES
from mist_torchrl.training import (
    REGIONAL_COMPILE,
)
from mist_torchrl.training.collectors import BACKENDS
from mist_torchrl.training.logger import LOGGER_BACKENDS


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
        library_check(check_choice, "env.", "task_descriptor", cfg.env.task_descriptor, DESCRIPTORS)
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


def warmup_frames(cfg: DictConfig) -> int:
    """The env steps collected before the first update: one trajectory of ``seq_len`` steps in some env row, at
    least ``collector.init_random_frames`` and one batch's worth of steps."""
    B, T = cfg.replay_buffer.batch_size, cfg.replay_buffer.seq_len
    return max(cfg.collector.init_random_frames, B * T, T * cfg.collector.num_envs)


def validate_latent(cfg: DictConfig) -> None:
    """``mist.latent`` and, with ``denoised`` / ``repo``, ``mist.denoised.*`` / ``mist.repo.*``: the library's own
    checks, plus what a parted latent does not support (pixels, independent blocks), before any compute."""
    from mist_torchrl.world_model.denoised import check_latent, denoised_options
    from mist_torchrl.world_model.repo import repo_options

    latent = OmegaConf.select(cfg, "mist.latent", default="stock")
    library_check(check_latent, "mist.", latent)
    if latent == "stock":
        return
    if latent == "denoised":
        library_check(denoised_options, "mist.", OmegaConf.to_container(cfg.mist.denoised),
                      free_bits=cfg.loss.free_bits)
    else:
        library_check(repo_options, "mist.", OmegaConf.to_container(cfg.mist.repo))
    pixels = bool(OmegaConf.select(cfg, "env.from_pixels", default=False)) or (
        cfg.env.name == "factored" and cfg.env.task == "pixels")
    if pixels:
        raise ConfigError(f"mist.latent={latent} supports vector observations only; this env gives pixels "
                          "(use mist.latent=stock, or a vector observation)")
    if cfg.networks.independent_blocks is True:
        raise ConfigError(f"mist.latent={latent} does not support networks.independent_blocks=true (each part has "
                          "its own block GRU); valid: networks.independent_blocks=false, or mist.latent=stock")


def validate_config(cfg: DictConfig) -> None:
    """Check every value ``mist_dreamer.py`` reads; raise :class:`ConfigError` on the first bad one."""
    if OmegaConf.select(cfg, "sequence.tasks"):
        from task_sequence import check_sequence

        check_sequence(cfg)
    validate_env(cfg)
    # A replayed sequence of one step has no transition to learn (TorchRL's lambda returns need two steps).
    positive_int(cfg, "replay_buffer.seq_len", minimum=2)
    if cfg.env.name == "factored":
        spec = load_spec(str(cfg.env.spec) if cfg.env.spec is not None else cfg.env.task)
        seq_len = cfg.replay_buffer.seq_len
        if isinstance(seq_len, int) and seq_len > spec.episode_length:  # sequences stay within one episode
            raise ConfigError(f"replay_buffer.seq_len={seq_len} is longer than an episode of factored/"
                              f"{spec.name} ({spec.episode_length} steps); valid: 2..{spec.episode_length}")
    need(isinstance(cfg.mist.enabled, bool), "mist.enabled", cfg.mist.enabled, "valid choices: true, false")
    for key in ("mist.mask",):
        need(isinstance(OmegaConf.select(cfg, key), bool), key, OmegaConf.select(cfg, key), "valid choices: true, false")
    library_check(check_choice, "mist.", "cover", cfg.mist.cover, COVERS)
    library_check(check_choice, "mist.", "gate", cfg.mist.gate, GATES)
    if cfg.mist.gate == "block" and cfg.networks.independent_blocks is not True:
        raise ConfigError("mist.gate=block gates whole latent blocks; it needs networks.independent_blocks=true")
    validate_latent(cfg)
    for key in ("mist.sufficiency", "mist.mi_weight", "mist.sparsity", "mist.adversary"):
        number(cfg, key, 0.0)
    if cfg.mist.adversary and not (cfg.mist.enabled and cfg.mist.mask):
        raise ConfigError(f"mist.adversary={cfg.mist.adversary} reads the coordinates the mask closes; it needs "
                          f"mist.enabled=true and mist.mask=true (got {cfg.mist.enabled} / {cfg.mist.mask}); valid "
                          "otherwise: mist.adversary=0")
    if cfg.mist.adversary and OmegaConf.select(cfg, "optim.compile") is True:
        raise ConfigError(f"mist.adversary={cfg.mist.adversary} reads the model loss's output through a hook, which "
                          "the whole compiled step (optim.compile=true) does not run; valid: optim.compile=false, "
                          "networks, world_model or losses")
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
                "replay_buffer.size", "replay_buffer.batch_size", "eval.episodes",
                "eval.probe_steps", "loss.imagination_horizon"):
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
    library_check(check_choice, "logger.", "backend", cfg.logger.backend, LOGGER_BACKENDS)
    need(cfg.logger.wandb_mode in ("offline", "online"), "logger.wandb_mode", cfg.logger.wandb_mode,
          "valid choices: offline, online")
    try:
        out = cfg.eval.out
    except Exception:  # noqa: BLE001 - an interpolation such as ${hydra:runtime.output_dir}: checked inside the run
        out = None
    if out is not None:
        check_writable_file(str(out))
    if cfg.resume is not None and not Path(str(cfg.resume)).exists():
        raise ConfigError(f"resume={str(cfg.resume)!r}: no such checkpoint folder")
    if cfg.resume is not None and not OmegaConf.select(cfg, "sequence.tasks"):  # a sequence resumes its own way
        resolve_checkpoint(str(cfg.resume), readable=True)


COLLECTOR_BACKENDS = BACKENDS




def validate_collector(cfg: DictConfig) -> None:
    """Check ``collector.workers``, ``backend``, ``sync``, ``ray_address`` and ``compile_policy``; raise
    :class:`ConfigError`."""
    c = cfg.collector
    positive_int(cfg, "collector.workers")
    need(c.num_envs % c.workers == 0, "collector.workers", c.workers,
         f"each worker steps collector.num_envs / workers envs: it must divide collector.num_envs={c.num_envs}")
    library_check(check_choice, "collector.", "backend", c.backend, COLLECTOR_BACKENDS)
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
