"""One entry point for every suite the recipe can train on."""

from __future__ import annotations

from pathlib import Path

import torch
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, InitTracker, TensorDictPrimer, TransformedEnv

from mist_torchrl import keys
from mist_torchrl.envs.factored import FactoredPOMDPEnv
from mist_torchrl.envs.spec import builtin_specs

__all__ = ["SUITES", "add_recurrent_primer", "make_env"]

#: Suites the recipe knows, by ``env=<suite>`` name.
SUITES = ("factored",)


def make_env(
    suite: str,
    *,
    task: str | None = None,
    spec: str | Path | dict | None = None,
    num_envs: int = 1,
    device: str | torch.device = "cpu",
    seed: int = 0,
) -> TransformedEnv:
    """Build a batched env of a suite, with ``InitTracker`` (``"is_init"``) appended.

    Args:
        suite: one of :data:`SUITES`.
        task: task name within the suite (factored: a built-in spec name).
        spec: factored only: a spec YAML path or dict; overrides ``task``.
        num_envs: batch size.
        device: env device.
        seed: seed of the env's per-episode randomness.

    Raises:
        ValueError: unknown suite or task, naming the valid ones.
    """
    if suite not in SUITES:
        raise ValueError(f"unknown env suite {suite!r}; valid suites: {', '.join(SUITES)}")
    if suite == "factored":
        if spec is None:
            names = builtin_specs()
            if task not in names:
                raise ValueError(f"unknown factored task {task!r}; valid tasks: {', '.join(sorted(names))}")
            spec = task
        base: EnvBase = FactoredPOMDPEnv(spec, num_envs=num_envs, device=device, seed=seed)
    env = TransformedEnv(base, InitTracker())
    env.set_seed(seed)
    return env


def add_recurrent_primer(env: TransformedEnv, *, state_dim: int, belief_dim: int) -> TransformedEnv:
    """Append a zero-valued ``state`` / ``belief`` primer (reset to zero at every episode start)."""
    env.append_transform(
        TensorDictPrimer(
            {keys.STATE: Unbounded(state_dim), keys.BELIEF: Unbounded(belief_dim)},
            random=False,
            default_value=0.0,
            expand_specs=True,
        )
    )
    return env
