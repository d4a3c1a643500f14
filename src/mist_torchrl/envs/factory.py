"""A picklable env constructor: everything :func:`~mist_torchrl.envs.make_env` needs, plus the distractors, the
task descriptor and the recurrent-state primer, as plain keyword arguments.

A collector worker (TorchRL ``MultiSyncCollector`` or ``RayCollector``) receives an :class:`EnvFactory` and builds
its envs in its own process; it pickles by reference, so a worker needs only the installed package.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

from mist_torchrl import keys
from mist_torchrl.arguments import check_choice
from mist_torchrl.envs.distractors import DistractorTransform
from mist_torchrl.envs.make import add_recurrent_primer, make_env
from mist_torchrl.envs.sequences import sequence_specs
from mist_torchrl.envs.spec import FactoredSpec, load_spec

__all__ = ["DESCRIPTORS", "EnvFactory", "WorkerEnv", "sequence_factories"]

#: Task-descriptor encoders (:func:`mist_torchrl.text.make_text_encoder`); ``none``: no ``"task"`` key.
DESCRIPTORS = ("none", "minilm", "roberta")


@dataclass(frozen=True)
class EnvFactory:
    """``factory(num_envs=..., seed=...)``: the suite's batched env (``make_env``), with distractors, task descriptor
    and, given ``state_dim`` / ``belief_dim``, the recurrent-state primer a DreamerV3 policy reads.

    Keyword Args:
        suite, task, spec: as :func:`~mist_torchrl.envs.make_env` (``spec``: factored only; a YAML path, a dict or a
            :class:`~mist_torchrl.envs.FactoredSpec`, which pickles with the factory).
        env_kwargs: further ``make_env`` keyword arguments (``from_pixels``, ``action_repeat``, ``render``,
            ``max_episode_steps``, ``parallel``, ``batched``, ``suite_kwargs``).
        distractors: :class:`~mist_torchrl.envs.DistractorTransform` keyword arguments (``random_walks``,
            ``oscillators``, ``controllable``, ``mode``); none when all counts are 0 or it is empty.
        task_descriptor: one of :data:`DESCRIPTORS`: append the encoded instruction as ``"task"`` (simulator suites).
    """

    suite: str
    task: str | None = None
    spec: str | Mapping | FactoredSpec | None = None
    env_kwargs: Mapping = field(default_factory=dict)
    distractors: Mapping = field(default_factory=dict)
    task_descriptor: str = "none"

    def __post_init__(self):
        check_choice("task_descriptor", self.task_descriptor, DESCRIPTORS)

    @property
    def pixels(self) -> bool:
        """Whether the env observes pixels (``from_pixels``, or a factored spec with ``obs.kind: pixels``)."""
        if bool(self.env_kwargs.get("from_pixels", False)):
            return True
        if self.suite != "factored" or (self.spec is None and self.task is None):
            return False
        return load_spec(self.spec if self.spec is not None else self.task).obs_kind == "pixels"

    def _transforms(self, seed: int) -> list:
        d = dict(self.distractors)
        if not d or d.get("random_walks", 0) + d.get("oscillators", 0) + d.get("controllable", 0) == 0:
            return []
        return [DistractorTransform(**d, obs_key=keys.PIXELS if self.pixels else keys.OBSERVATION, seed=seed)]

    def __call__(self, *, num_envs: int, seed: int, state_dim: int | None = None, belief_dim: int | None = None):
        env = make_env(self.suite, task=self.task, spec=self.spec, num_envs=num_envs, seed=seed,
                       transforms=self._transforms(seed), **dict(self.env_kwargs))
        if self.task_descriptor != "none":
            from mist_torchrl.text import TaskDescriptor, shared_text_encoder

            descriptor = shared_text_encoder(self.task_descriptor).encode([env.suite_info.instruction])[0]
            env.append_transform(TaskDescriptor(descriptor))
        if state_dim is not None:
            add_recurrent_primer(env, state_dim=state_dim, belief_dim=belief_dim)
        return env


@dataclass(frozen=True)
class WorkerEnv:
    """Picklable constructor of one collector worker's env: ``factory`` with ``num_envs`` envs from ``seed`` (env ``i``
    gets ``seed + i``) and the policy's recurrent-state primer. Each worker of a ``MultiSyncCollector`` or a
    ``RayCollector`` calls it in its own process, so no env crosses a process boundary."""

    factory: EnvFactory
    num_envs: int
    seed: int
    state_dim: int
    belief_dim: int

    def __call__(self):
        # Called in the worker's own process: seed its torch RNG (the policy's exploration noise). A spawned
        # worker starts from torch's default seed, so without this every worker would draw the same noise.
        torch.manual_seed(self.seed)
        return self.factory(num_envs=self.num_envs, seed=self.seed, state_dim=self.state_dim,
                            belief_dim=self.belief_dim)


def sequence_factories(specs: str | list | tuple, *, env_kwargs: Mapping | None = None,
                       distractors: Mapping | None = None, task_descriptor: str = "none") -> list[EnvFactory]:
    """One factored :class:`EnvFactory` per task of a task sequence (:func:`~mist_torchrl.envs.sequence_specs`):
    ``factories[i](num_envs=..., seed=...)`` builds task ``i``'s env, whose spec draws its maps ``per_name``.

    Args:
        specs: a name in :data:`~mist_torchrl.envs.SEQUENCES` or a list of specs, in training order.

    Keyword Args:
        env_kwargs, distractors, task_descriptor: as :class:`EnvFactory`, the same for every task.

    Examples:
        >>> factories = sequence_factories("move")
        >>> [f(num_envs=1, seed=0).suite_info.mist_factors[:2] for f in factories]
        [('agent_x', 'agent_y'), ('hand_x', 'hand_y'), ('hand_x', 'hand_y')]
    """
    return [EnvFactory(suite="factored", task=s.name, spec=s, env_kwargs=dict(env_kwargs or {}),
                       distractors=dict(distractors or {}), task_descriptor=task_descriptor)
            for s in sequence_specs(specs)]
