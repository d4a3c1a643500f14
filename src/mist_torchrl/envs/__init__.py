"""Environments: the built-in factored POMDP (more suites in later releases)."""

from mist_torchrl.envs.factored import FactoredPOMDPEnv
from mist_torchrl.envs.make import SUITES, add_recurrent_primer, make_env
from mist_torchrl.envs.spec import FactoredSpec, SpecError, builtin_specs, load_spec, mist_set

__all__ = [
    "SUITES",
    "FactoredPOMDPEnv",
    "FactoredSpec",
    "SpecError",
    "add_recurrent_primer",
    "builtin_specs",
    "load_spec",
    "make_env",
    "mist_set",
]
