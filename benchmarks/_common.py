"""What the DreamerV3 benchmarks share: the recipes' default settings as constants, ``key=value`` overrides on them,
and the env, agent, optimizer, replay buffer and collector those settings give, built by library calls with
explicit keyword arguments (:class:`~mist_torchrl.envs.EnvFactory`, :func:`~mist_torchrl.agent.agent_spec` +
:func:`~mist_torchrl.agent.make_agent`, :func:`~mist_torchrl.training.make_dreamer_optimizer`,
:func:`~mist_torchrl.training.sequence_replay_buffer`, :func:`~mist_torchrl.training.make_collector`).

The settings keep the recipes' key names (``networks.hidden_dim``, ``mist.gate``, ``collector.num_envs``, ...), so a
benchmark's command-line overrides read as they did when the benchmarks composed the recipe's hydra config; the
values are copied from ``recipes/config`` (only the keys a benchmark reads), and each builder maps them to the library
arguments the recipe passes (``recipes/dreamer_builders.py``). Nothing here imports a recipe.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from mist_torchrl.agent import agent_spec, make_agent
from mist_torchrl.envs import EnvFactory
from mist_torchrl.training import make_collector, make_dreamer_optimizer, sequence_replay_buffer
from mist_torchrl.world_model.latents import latent_spec

_DISTRACTORS = {"random_walks": 0, "oscillators": 0, "controllable": 0, "mode": "append"}


def _simulator_env(name: str, task: str, *, action_repeat: int, camera, **extra) -> dict:
    """A simulator suite's env group (``recipes/config/env/<name>.yaml``) at its default values."""
    return {"name": name, "task": task, "spec": None, "from_pixels": False, "action_repeat": action_repeat,
            "max_episode_steps": None, "parallel": False, **extra,
            "render": {"width": 64, "height": 64, "camera": camera, "fast": True},
            "distractors": dict(_DISTRACTORS), "task_descriptor": "none"}


#: ``mist_dreamer.py``'s env groups (``env=<suite>``), each at its defaults: ``recipes/config/env/*.yaml``.
ENV_GROUPS = {
    "factored": {"name": "factored", "task": "default", "spec": None, "distractors": dict(_DISTRACTORS)},
    "dmc": _simulator_env("dmc", "cheetah-run", action_repeat=2, camera=0, batched=True),
    "metaworld": _simulator_env("metaworld", "door-open", action_repeat=1, camera="corner2", batched=True),
    "robosuite": _simulator_env("robosuite", "lift", action_repeat=1, camera="agentview", batched=False, horizon=500,
                                probe_variant=None),
    "kitchen": _simulator_env("kitchen", "microwave", action_repeat=1, camera=None),
}

#: ``mist_dreamer.py``'s defaults (``recipes/config/config.yaml``, ``preset=default``, ``env=factored``): the keys the
#: benchmarks read (mist, collector, replay buffer, optimizer, networks, loss).
DREAMER = {
    "seed": 0,
    "mist": {"enabled": True, "mask": True, "cover": "both", "gate": "paper", "sufficiency": 1.0, "descriptor": "auto",
             "sufficiency_horizon": 1, "mi_weight": 0.1, "sparsity": 1.0, "schedule_start": 0.1, "schedule_end": 1.0,
             "lr": 1.0e-3, "mine_hidden": 128, "latent": "stock",
             "denoised": {"beta": 0.25, "free_nats": None, "actor_input": "x"},
             "repo": {"epsilon": 0.5, "beta_init": 1.0e-5, "beta_lr": 1.0e-4}},
    "collector": {"total_frames": 40_000, "num_envs": 8, "frames_per_batch": 400, "init_random_frames": 2000,
                  "workers": 1, "backend": "local", "ray_address": None, "compile_policy": False},
    "replay_buffer": {"size": 200_000, "batch_size": 16, "seq_len": 16, "pixels_once": True, "memmap": False},
    "optim": {"model_lr": 3.0e-3, "lr": 1.0e-3, "agc": 0.3, "foreach": True, "compile": False, "warmup_steps": 100,
              "train_ratio": 16},
    "networks": {"hidden_dim": 64, "rnn_hidden_dim": 64, "num_categoricals": 8, "num_classes": 8, "obs_embed_dim": 64,
                 "mlp_layers": 2, "num_blocks": 8, "independent_blocks": False, "cnn_depth": 16,
                 "policy_min_std": 0.1, "policy_max_std": 1.0},
    "loss": {"imagination_horizon": 10, "gamma": 0.985, "lmbda": 0.95, "free_bits": 1.0, "entropy_bonus": 3.0e-4,
             "replay_value_loss_weight": 0.3, "slow_critic_tau": 0.02},
}

#: ``mist_dreamer.py``'s presets (``preset=<name>``, applied over the config): ``recipes/config/preset/*.yaml``, the
#: keys of :data:`DREAMER` they set.
DREAMER_PRESETS = {
    "default": {},
    "debug": {
        "collector": {"total_frames": 1200, "num_envs": 4, "frames_per_batch": 200, "init_random_frames": 400},
        "replay_buffer": {"size": 5000, "batch_size": 4, "seq_len": 16},
        "optim": {"warmup_steps": 10, "train_ratio": 16},
        "networks": {"hidden_dim": 16, "rnn_hidden_dim": 16, "num_categoricals": 4, "num_classes": 4,
                     "obs_embed_dim": 16, "mlp_layers": 1, "num_blocks": 4, "cnn_depth": 4},
        "loss": {"imagination_horizon": 5},
    },
}

#: ``probing_table.py``'s defaults (``recipes/config/probing/config.yaml``, ``preset=default``: factored
#: ``probe_mass``): the keys ``benchmarks/probing_cost.py`` reads.
PROBING = {
    "seed": 0,
    "env": {**ENV_GROUPS["factored"], "task": "probe_mass"},
    "budget": {"frames": 32_000, "num_envs": 8, "frames_per_batch": 400},
    "skills": {"dim": 8, "every": 50, "num_cells": 256, "depth": 2, "lr": 3.0e-4, "gamma": 0.99, "tau": 0.005,
               "alpha_init": 0.1, "batch_size": 256, "buffer_size": 100_000, "utd_ratio": 0.25,
               "latent_updates_per_frame": 0.05},
    "mist": {"library": "metra", "probing_fraction": 0.1, "candidates": 3, "keep": 1, "factors": "hidden",
             "rollout_length": "auto", "segment_length": 8, "segment_window": "auto", "segment_at": "end",
             "scoring": "joint", "scoring_encoder": "auto", "scoring_split": "auto", "encoder_dim": 32,
             "encoder_hidden": 256, "encoder_updates": 200, "encoder_lr": 1.0e-3},
    "plan2explore": {"members": 5, "hidden": 256, "depth": 2},
    "world_model": {"updates": 1500, "batch_size": 16, "seq_len": 16, "model_lr": 3.0e-3},
    "networks": copy.deepcopy(DREAMER["networks"]),  # as recipes/config/config.yaml
    "loss": copy.deepcopy(DREAMER["loss"]),
}


def _merge(base: dict, over: Mapping) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        out[key] = _merge(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), dict) else value
    return out


def settings(overrides: Sequence[str] = (), *, defaults: Mapping = DREAMER, env: str | None = "factored",
             presets: Mapping | None = None) -> DictConfig:
    """``defaults`` with ``overrides`` (``key=value``, values parsed as YAML, as hydra parses them), read-only.

    ``env``: the env group (``ENV_GROUPS``) put under ``env``, chosen again by an ``env=<suite>`` override; ``None``:
    ``defaults`` has its own ``env`` and takes no ``env=``. ``presets``: the ``preset=<name>`` choices (applied over
    the defaults, before the ``key=value`` overrides, as hydra's defaults list orders them); ``None``: no ``preset=``.

    Raises:
        ValueError: an override without ``=``, an unknown group option, or a key the benchmark does not read (one line).
    """
    groups, values = {}, []
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r}: expected key=value")
        if key in ("env", "preset"):
            options = ENV_GROUPS if key == "env" else presets
            if options is None or (key == "env" and env is None):
                raise ValueError(f"override {item!r}: this benchmark takes no {key}= group")
            if value not in options:
                raise ValueError(f"unknown {key} {value!r}; valid choices for {key}: {', '.join(options)}")
            groups[key] = value
        else:
            values.append(item)
    cfg = copy.deepcopy(dict(defaults))
    if env is not None:
        cfg = {"env": copy.deepcopy(ENV_GROUPS[groups.get("env", env)]), **cfg}
    if presets is not None:
        cfg = _merge(cfg, presets[groups.get("preset", "default")])
    cfg = OmegaConf.create(cfg)
    OmegaConf.set_struct(cfg, True)  # a key outside the settings is an error, not silently ignored
    try:
        cfg.merge_with_dotlist(values)
    except Exception as err:  # noqa: BLE001 - omegaconf's errors are multi-line
        raise ValueError(f"overrides {values}: {str(err).splitlines()[0]}") from None
    OmegaConf.set_readonly(cfg, True)
    return cfg


# --------------------------------------------------------------------------- builders (recipes/dreamer_builders.py)
_COMMON_ENV_KEYS = {"name", "task", "spec", "from_pixels", "action_repeat", "max_episode_steps", "parallel", "batched",
                    "render", "distractors", "task_descriptor"}


def env_factory(env: DictConfig) -> EnvFactory:
    """The :class:`~mist_torchrl.envs.EnvFactory` of an env group's settings, as ``mist_dreamer.py`` builds it."""
    distractors = OmegaConf.to_container(env.distractors)
    if env.name == "factored":
        return EnvFactory(suite="factored", task=env.task, spec=None if env.spec is None else str(env.spec),
                          distractors=distractors)
    env_kwargs = {"from_pixels": env.from_pixels, "action_repeat": env.action_repeat,
                  "render": OmegaConf.to_container(env.render), "max_episode_steps": env.max_episode_steps,
                  "parallel": env.parallel, "batched": env.get("batched", False) and not env.parallel,
                  "suite_kwargs": {k: v for k, v in OmegaConf.to_container(env).items()
                                   if k not in _COMMON_ENV_KEYS}}  # robosuite: horizon, probe_variant
    return EnvFactory(suite=env.name, task=env.task, env_kwargs=env_kwargs, distractors=distractors,
                      task_descriptor=env.task_descriptor)


def build_env(cfg: DictConfig, *, num_envs: int, seed: int, parts=None):
    """``cfg.env``'s batched env, with the recurrent-state primer of ``parts`` (an agent) when given."""
    dims = {} if parts is None else {"state_dim": parts.state_dim, "belief_dim": parts.belief_dim}
    return env_factory(cfg.env)(num_envs=num_envs, seed=seed, **dims)


def build_agent(cfg: DictConfig, env, device: torch.device | str = "cpu", *, mist: bool | None = None):
    """The agent of ``cfg.networks`` / ``cfg.loss`` / ``cfg.mist`` on ``env`` (``mist``: ``cfg.mist.enabled`` unless
    given; ``False``: plain DreamerV3, the probing table's world model and a latent explorer's)."""
    n, lo = cfg.networks, cfg.loss
    dreamer = {"hidden_dim": n.hidden_dim, "rnn_hidden_dim": n.rnn_hidden_dim,
               "num_categoricals": n.num_categoricals, "num_classes": n.num_classes,
               "obs_embed_dim": n.obs_embed_dim, "mlp_layers": n.mlp_layers, "num_blocks": n.num_blocks,
               "independent_blocks": n.independent_blocks, "cnn_depth": n.cnn_depth,
               "policy_min_std": n.policy_min_std, "policy_max_std": n.policy_max_std,
               "imagination_horizon": lo.imagination_horizon, "gamma": lo.gamma, "lmbda": lo.lmbda,
               "free_bits": lo.free_bits, "entropy_bonus": lo.entropy_bonus,
               "replay_value_loss_weight": lo.replay_value_loss_weight, "slow_critic_tau": lo.slow_critic_tau}
    latent = OmegaConf.select(cfg, "mist.latent", default="stock")  # as recipes/dreamer_builders.py
    options = OmegaConf.select(cfg, f"mist.{latent}", default=None) if latent != "stock" else None
    dreamer.update(latent_spec(latent, OmegaConf.to_container(options) if options else {}))
    if not (cfg.mist.enabled if mist is None else mist):
        return make_agent(agent_spec(env, dreamer=dreamer), device=device)
    m = cfg.mist
    has_task = OmegaConf.select(cfg, "env.task_descriptor", default="none") not in (None, "none")
    structure = {"cover": m.cover, "use_mask": m.mask, "mine_hidden": m.mine_hidden, "gate": m.gate,
                 "masked_dynamics": m.sufficiency_horizon > 1}
    structure_loss = {"use_task": m.descriptor == "task" or (m.descriptor == "auto" and has_task),
                      "lambda_sufficiency": m.sufficiency, "mi_weight_end": m.mi_weight, "sparsity_end": m.sparsity,
                      "schedule_start": m.schedule_start, "schedule_end": m.schedule_end,
                      "sufficiency_horizon": m.sufficiency_horizon}
    return make_agent(agent_spec(env, dreamer=dreamer, structure=structure, structure_loss=structure_loss),
                      device=device)


def build_optimizer(cfg: DictConfig, parts, optimizer_class=None) -> torch.optim.Optimizer:
    """The learner's optimizer: world model at ``optim.model_lr``, structure at ``mist.lr``, actor and value at
    ``optim.lr`` (``optimizer_class``: ``None`` for ``optim.foreach``'s choice)."""
    o = cfg.optim
    return make_dreamer_optimizer(parts.loss, model_lr=o.model_lr, lr=o.lr, structure=parts.structure,
                                  structure_lr=cfg.mist.lr, agc=o.agc, warmup_steps=o.warmup_steps, foreach=o.foreach,
                                  optimizer_class=optimizer_class)


def build_replay_buffer(cfg: DictConfig, *, obs_key: str, episode_length: int | None, memmap_dir: Path | None,
                        pixels_once: bool | None = None):
    """The recipe's ``[num_envs, time]`` sequence buffer (``replay_buffer.*``; ``pixels_once``: that key unless
    given), pixel frames stored once when ``obs_key`` is ``"pixels"`` and ``pixels_once``."""
    rb = cfg.replay_buffer
    once = rb.pixels_once if pixels_once is None else pixels_once
    return sequence_replay_buffer(size=rb.size, batch_size=rb.batch_size, seq_len=rb.seq_len,
                                  shared_obs_key="pixels" if once and obs_key == "pixels" else None,
                                  episode_length=episode_length, memmap_dir=memmap_dir)


def build_collector(cfg: DictConfig, env, parts, device: torch.device | str = "cpu"):
    """The recipe's collector of a fresh run over ``parts.policy``: one TorchRL ``Collector`` over ``env``
    (``collector.workers=1``, ``backend=local``), else ``collector.workers`` processes (or Ray actors) that build
    their own envs."""
    c = cfg.collector
    workers = {}
    if c.workers > 1 or c.backend == "ray":
        workers = {"factory": env_factory(cfg.env), "num_envs": c.num_envs, "workers": c.workers,
                   "backend": c.backend, "ray_address": c.ray_address, "seed": cfg.seed,
                   "state_dim": parts.state_dim, "belief_dim": parts.belief_dim}
    return make_collector(parts.policy, device=torch.device(device), env=env, frames_per_batch=c.frames_per_batch,
                          total_frames=max(c.total_frames, c.frames_per_batch),
                          init_random_frames=max(0, c.init_random_frames), compile_policy=c.compile_policy, **workers)


def warmup_frames(cfg: DictConfig) -> int:
    """The env steps ``mist_dreamer.py`` collects before its first update: at least ``collector.init_random_frames``,
    one batch's worth of steps and one ``seq_len`` trajectory in every env row."""
    B, T = cfg.replay_buffer.batch_size, cfg.replay_buffer.seq_len
    return max(cfg.collector.init_random_frames, B * T, T * cfg.collector.num_envs)
