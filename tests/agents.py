"""Envs, agents, optimizers and collectors as ``recipes/mist_dreamer.py`` builds them for its config, built here from
the library with explicit keyword arguments (no config, no recipe module).

The values are those of ``recipes/config/config.yaml`` (the default preset), ``preset/debug.yaml`` and
``env/<suite>.yaml``, written out; what the recipe hands the library for them is ``recipes/dreamer_builders.py``
(``env_factory``, ``agent_spec``, ``build_optimizer``, ``build_collector``).
"""

from __future__ import annotations

import torch

from mist_torchrl.agent import agent_spec, make_agent
from mist_torchrl.envs import EnvFactory
from mist_torchrl.training import make_collector, make_dreamer_optimizer

#: ``networks.*`` and ``loss.*`` of the default config: :func:`~mist_torchrl.world_model.make_dreamer_v3`'s arguments.
DREAMER = {"hidden_dim": 64, "rnn_hidden_dim": 64, "num_categoricals": 8, "num_classes": 8, "obs_embed_dim": 64,
           "mlp_layers": 2, "num_blocks": 8, "independent_blocks": False, "cnn_depth": 16, "policy_min_std": 0.1,
           "policy_max_std": 1.0, "imagination_horizon": 10, "gamma": 0.985, "lmbda": 0.95, "free_bits": 1.0,
           "entropy_bonus": 3.0e-4, "replay_value_loss_weight": 0.3, "slow_critic_tau": 0.02}
#: The same with ``preset=debug``'s sizes.
DEBUG_DREAMER = {**DREAMER, "hidden_dim": 16, "rnn_hidden_dim": 16, "num_categoricals": 4, "num_classes": 4,
                 "obs_embed_dim": 16, "mlp_layers": 1, "num_blocks": 4, "cnn_depth": 4, "imagination_horizon": 5}
#: ``mist.*`` defaults as :class:`~mist_torchrl.structure.MistStructure` arguments (beyond what the world model fixes)
#: and :class:`~mist_torchrl.structure.MistStructureLoss` arguments (``use_task``: ``mist.descriptor=auto`` without a
#: task descriptor).
MIST_STRUCTURE = {"cover": "both", "use_mask": True, "mine_hidden": 128, "gate": "paper", "masked_dynamics": False}
MIST_LOSS = {"use_task": False, "lambda_sufficiency": 1.0, "mi_weight_end": 0.1, "sparsity_end": 1.0,
             "schedule_start": 0.1, "schedule_end": 1.0, "sufficiency_horizon": 1}
#: ``optim.*`` defaults (and ``mist.lr``) as :func:`~mist_torchrl.training.make_dreamer_optimizer` arguments;
#: ``preset=debug`` has ``warmup_steps=10``.
OPTIM = {"model_lr": 3.0e-3, "lr": 1.0e-3, "structure_lr": 1.0e-3, "agc": 0.3, "warmup_steps": 100, "foreach": True}

#: ``env.task`` of each suite's ``env/<suite>.yaml``.
TASKS = {"factored": "default", "dmc": "cheetah-run", "metaworld": "door-open", "kitchen": "microwave",
         "robosuite": "lift"}
_COMMON = {"from_pixels": False, "max_episode_steps": None, "parallel": False}
_RENDER = {"width": 64, "height": 64, "fast": True}
#: ``env/<suite>.yaml`` as the recipe hands it to :class:`~mist_torchrl.envs.EnvFactory` (``env_kwargs``).
SUITE_ENV = {
    "dmc": {**_COMMON, "action_repeat": 2, "render": {**_RENDER, "camera": 0}, "batched": True, "suite_kwargs": {}},
    "metaworld": {**_COMMON, "action_repeat": 1, "render": {**_RENDER, "camera": "corner2"}, "batched": True,
                  "suite_kwargs": {}},
    "kitchen": {**_COMMON, "action_repeat": 1, "render": {**_RENDER, "camera": None}, "batched": False,
                "suite_kwargs": {}},
    "robosuite": {**_COMMON, "action_repeat": 1, "render": {**_RENDER, "camera": "agentview"}, "batched": False,
                  "suite_kwargs": {"horizon": 500, "probe_variant": None}},
}


def env_factory(suite: str = "factored", task: str | None = None, **env) -> EnvFactory:
    """The recipe's env factory for ``env=<suite> env.task=<task>`` with ``env.<key>=<value>`` for each of ``env``
    (simulator suites: ``env_kwargs`` keys; ``env.parallel=true`` turns ``batched`` off, as the recipe does)."""
    task = TASKS[suite] if task is None else task
    if suite == "factored":
        if env:
            raise ValueError(f"env=factored takes env.task and env.spec only, got {sorted(env)}")
        return EnvFactory(suite="factored", task=task)
    kwargs = {**SUITE_ENV[suite], **env}
    kwargs["batched"] = kwargs["batched"] and not kwargs["parallel"]
    return EnvFactory(suite=suite, task=task, env_kwargs=kwargs)


def agent(env, *, dreamer: dict = DREAMER, mist: bool = True, device: torch.device | str = "cpu"):
    """The recipe's agent on ``env``: MIST-WM with the default ``mist.*`` (``mist=True``, the default config) or plain
    DreamerV3 (``mist.enabled=false``), of ``dreamer``'s sizes (:data:`DREAMER` or :data:`DEBUG_DREAMER`)."""
    if not mist:
        return make_agent(agent_spec(env, dreamer=dict(dreamer)), device=device)
    return make_agent(agent_spec(env, dreamer=dict(dreamer), structure=dict(MIST_STRUCTURE),
                                 structure_loss=dict(MIST_LOSS)), device=device)


def optimizer(parts, **optim) -> torch.optim.Optimizer:
    """The recipe's learner optimizer of ``parts`` (:data:`OPTIM`, with ``optim``'s values instead)."""
    o = {**OPTIM, **optim}
    return make_dreamer_optimizer(parts.loss, model_lr=o["model_lr"], lr=o["lr"], structure=parts.structure,
                                  structure_lr=o["structure_lr"], agc=o["agc"], warmup_steps=o["warmup_steps"],
                                  foreach=o["foreach"])


def collector(env, policy, *, frames_per_batch: int, total_frames: int, init_random_frames: int,
              compile_policy: bool = False, factory: EnvFactory | None = None, num_envs: int = 1, workers: int = 1,
              backend: str = "local", parts=None, device: torch.device | str = "cpu"):
    """The recipe's collector of a fresh run (seed 0): one ``Collector`` over ``env`` (``workers=1``,
    ``backend="local"``), else ``workers`` processes building their own envs from ``factory`` (``parts``: the
    recurrent-state sizes)."""
    workers_kwargs = {}
    if workers > 1 or backend == "ray":
        workers_kwargs = {"factory": factory, "num_envs": num_envs, "workers": workers, "backend": backend,
                          "ray_address": None, "seed": 0, "state_dim": parts.state_dim, "belief_dim": parts.belief_dim}
    return make_collector(policy, device=torch.device(device), env=env, frames_per_batch=frames_per_batch,
                          total_frames=max(total_frames, frames_per_batch), init_random_frames=init_random_frames,
                          compile_policy=compile_policy, **workers_kwargs)
