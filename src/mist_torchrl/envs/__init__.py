"""Environments: the built-in factored POMDP and the simulator suites (DMControl, Meta-World,
RoboSuite, Franka Kitchen), all built by :func:`make_env` with one tensordict layout."""

from mist_torchrl.envs.common import MissingDependencyError, SimulatorGuard, SuiteInfo, UnknownTaskError
from mist_torchrl.envs.distractors import DistractorTransform
from mist_torchrl.envs.factored import FactoredPOMDPEnv
from mist_torchrl.envs.factory import DESCRIPTORS, EnvFactory, WorkerEnv, sequence_factories
from mist_torchrl.envs.make import SUITE_EXTRAS, SUITES, add_recurrent_primer, canonical_task, make_env, suite_tasks
from mist_torchrl.envs.sequences import SEQUENCES, sequence_specs
from mist_torchrl.envs.spec import FactoredSpec, SpecError, builtin_specs, load_spec, mist_set, spec_dict

__all__ = [
    "DESCRIPTORS",
    "SEQUENCES",
    "SUITES",
    "SUITE_EXTRAS",
    "DistractorTransform",
    "EnvFactory",
    "FactoredPOMDPEnv",
    "FactoredSpec",
    "MissingDependencyError",
    "SimulatorGuard",
    "SpecError",
    "SuiteInfo",
    "UnknownTaskError",
    "WorkerEnv",
    "add_recurrent_primer",
    "builtin_specs",
    "canonical_task",
    "load_spec",
    "make_env",
    "mist_set",
    "sequence_factories",
    "sequence_specs",
    "spec_dict",
    "suite_tasks",
]
