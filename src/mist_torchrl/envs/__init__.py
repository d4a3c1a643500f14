"""Environments: the built-in factored POMDP (more suites in later releases)."""

from mist_torchrl.envs.factored import FactoredPOMDPEnv
from mist_torchrl.envs.spec import FactoredSpec, SpecError, builtin_specs, load_spec, mist_set

__all__ = ["FactoredPOMDPEnv", "FactoredSpec", "SpecError", "builtin_specs", "load_spec", "mist_set"]
