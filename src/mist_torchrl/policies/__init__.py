"""Policies on the MIST states: actor / value / Q networks for TorchRL's PPO and SAC losses, the transform that writes
the MIST states of a frozen world model into an env's tensordicts, and world-model adaptation during a policy run."""

from mist_torchrl.policies.adaptation import WorldModelAdaptationLoss, WorldModelAdapter
from mist_torchrl.policies.mist_state import FEATURES, MIST_OBS, MistStateTransform
from mist_torchrl.policies.networks import FrozenNormPolicy, mlp_actor, mlp_qvalue, mlp_value
from mist_torchrl.policies.run import INPUTS, PolicyRun, policy_env

__all__ = ["FEATURES", "INPUTS", "MIST_OBS", "FrozenNormPolicy", "MistStateTransform", "PolicyRun",
           "WorldModelAdaptationLoss", "WorldModelAdapter", "mlp_actor", "mlp_qvalue", "mlp_value", "policy_env"]
