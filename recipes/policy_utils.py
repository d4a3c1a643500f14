"""What ``mist_ppo.py`` and ``mist_sac.py`` share: config checks, and the config of a policy run
(:class:`~mist_torchrl.policies.run.PolicyRun`)."""

from __future__ import annotations

import contextlib
from pathlib import Path

import torch
from config_checks import ConfigError, check_writable_file, library_check, need, number, positive_int
from dreamer_builders import env_factory
from dreamer_config import validate_env
from omegaconf import DictConfig, OmegaConf

from mist_torchrl import keys
from mist_torchrl.agent import load_agent
from mist_torchrl.arguments import check_choice
from mist_torchrl.policies.run import INPUTS, PolicyRun
from mist_torchrl.training import LOGGER_BACKENDS, resolve_checkpoint

POLICY_OBS = keys.POLICY_OBS  # the (normalised) input of the actor and the critics
EVAL_SEED_OFFSET = 10_000


def validate_policy_config(cfg: DictConfig, *, positive: tuple = (), booleans: tuple = (),
                           check_world_model: bool = True) -> None:
    """Check the keys every policy recipe reads (``env``, ``policy``, ``collector``, ``eval``, ``logger``),
    plus the recipe's own ``positive`` ints and ``booleans``; raise :class:`ConfigError`.

    ``check_world_model=False`` skips the check that ``policy.world_model`` exists (a grid checks its
    policy runs before the world models they read are trained)."""
    validate_env(cfg)
    p = cfg.policy
    need(p.input in INPUTS, "policy.input", p.input, f"valid choices: {', '.join(INPUTS)}")
    if p.input != "observation":
        if p.world_model is None:
            raise ConfigError(f"policy.input={p.input} reads a trained world model: set policy.world_model=<a "
                              "checkpoint folder of mist_dreamer.py (checkpoint.every=...)>, or use "
                              "policy.input=observation")
        try:
            if check_world_model:
                resolve_checkpoint(str(p.world_model), readable=True)
        except (FileNotFoundError, ValueError) as err:
            raise ConfigError(f"policy.world_model: {err}") from None
    pixels = cfg.env.get("from_pixels") or (cfg.env.name == "factored" and cfg.env.spec is None
                                             and cfg.env.task == "pixels")
    if p.input == "observation" and pixels:
        raise ConfigError("policy.input=observation reads the observation with an MLP; pixel observations need "
                          "policy.input=mist or latent (a world model encodes them)")
    for key in ("policy.sample_latent", "policy.normalize_observation", "logger.progress", *booleans):
        value = OmegaConf.select(cfg, key)
        need(isinstance(value, bool), key, value, "valid choices: true, false")
    for key in ("policy.num_cells", "policy.depth", "collector.total_frames", "collector.num_envs",
                "collector.frames_per_batch", "eval.episodes", *positive):
        positive_int(cfg, key)
    positive_int(cfg, "eval.every", minimum=0)
    c = cfg.collector
    need(c.frames_per_batch % c.num_envs == 0, "collector.frames_per_batch", c.frames_per_batch,
         f"must be a multiple of collector.num_envs={c.num_envs}")
    library_check(check_choice, "logger.", "backend", cfg.logger.backend, LOGGER_BACKENDS)
    a = cfg.adapt
    need(isinstance(a.enabled, bool), "adapt.enabled", a.enabled, "valid choices: true, false")
    need(not (a.enabled and p.input == "observation"), "adapt.enabled", a.enabled,
         "policy.input=observation reads no world model to adapt; use policy.input=mist or latent")
    for key in ("adapt.batch_size", "adapt.seq_len", "adapt.buffer_size"):
        positive_int(cfg, key)
    for key in ("adapt.train_ratio", "adapt.model_lr", "adapt.structure_lr"):
        number(cfg, key, 0.0, open_low=True)
    if cfg.eval.out is not None:
        check_writable_file(str(cfg.eval.out))


def load_world_model(cfg: DictConfig, device: torch.device):
    """The frozen agent of ``policy.world_model`` (``None`` for ``policy.input=observation``)."""
    if cfg.policy.input == "observation":
        return None
    parts, _ = load_agent(cfg.policy.world_model, device=device)
    parts.loss.requires_grad_(False)  # frozen: the policy recipe trains its own networks only
    return parts


def policy_run(cfg: DictConfig, envs: contextlib.ExitStack, parts) -> PolicyRun:
    """The :class:`~mist_torchrl.policies.run.PolicyRun` of ``cfg`` on the frozen world model ``parts``."""
    c, a, p = cfg.collector, cfg.adapt, cfg.policy
    adapt = None
    if a.enabled:
        adapt = dict(batch_size=a.batch_size, seq_len=a.seq_len, size=a.buffer_size, model_lr=a.model_lr,
                     structure_lr=a.structure_lr,
                     updates_per_batch=max(1, round(c.frames_per_batch * a.train_ratio / (a.batch_size * a.seq_len))))
    try:
        return PolicyRun(make_env=env_factory(cfg), envs=envs, parts=parts, features=p.input,
                         sample_latent=p.sample_latent, normalize=p.normalize_observation, num_envs=c.num_envs,
                         eval_episodes=cfg.eval.episodes, seed=cfg.seed, eval_seed=cfg.seed + EVAL_SEED_OFFSET,
                         total_frames=c.total_frames, eval_every=cfg.eval.every, adapt=adapt)
    except ValueError as err:  # the one argument only the built env can check: the episode length
        raise ConfigError(f"adapt.{err}") from None


def finish(cfg: DictConfig, run: PolicyRun, *, recipe: str, run_dir: Path, frames: int, updates: int, wall: float,
           metrics: dict) -> dict:
    """Write the result JSON (``eval.out``) and the curve, print the summary; return the result."""
    p = cfg.policy
    header = {
        "recipe": recipe, "env": cfg.env.name,
        "task": cfg.env.task if cfg.env.get("spec") is None else str(cfg.env.spec), "seed": cfg.seed,
        "policy_input": p.input,
        "world_model": str(resolve_checkpoint(str(p.world_model))) if p.input != "observation" else None,
    }
    return run.finish(header=header, label=f"{recipe.removeprefix('mist_').upper()} on {p.input}", run_dir=run_dir,
                      out=cfg.eval.out, frames=frames, updates=updates, wall=wall, metrics=metrics)


__all__ = ["EVAL_SEED_OFFSET", "INPUTS", "POLICY_OBS", "finish", "load_world_model", "policy_run",
           "validate_policy_config"]
