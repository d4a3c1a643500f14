"""Policies that read MIST states: MLP actor / critics for TorchRL's PPO and SAC losses, and a
policy that reads its input through frozen normalisation statistics (for evaluation)."""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.envs import VecNorm
from torchrl.envs.utils import ExplorationType
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

__all__ = ["FrozenNormPolicy", "mlp_actor", "mlp_qvalue", "mlp_value"]


def _mlp(in_dim: int, out_dim: int, *, num_cells: int, depth: int, device) -> MLP:
    return MLP(in_features=in_dim, out_features=out_dim, num_cells=[num_cells] * depth, activation_class=nn.ReLU,
               device=device)


def mlp_actor(*, in_key: NestedKey, in_dim: int, action_spec: Bounded, num_cells: int = 256, depth: int = 3,
              device: torch.device | str = "cpu") -> ProbabilisticActor:
    """A ``TanhNormal`` actor over ``depth`` x ``num_cells`` ReLU layers, in the action bounds of ``action_spec``
    (writes ``action``, ``loc``, ``scale`` and ``action_log_prob``)."""
    action_dim = int(action_spec.shape[-1])
    low, high = (b.reshape(-1, action_dim)[0].to(device) for b in (action_spec.space.low, action_spec.space.high))
    net = nn.Sequential(_mlp(in_dim, 2 * action_dim, num_cells=num_cells, depth=depth, device=device),
                        NormalParamExtractor())
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[in_key], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec.to(device),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )


def mlp_value(*, in_key: NestedKey, in_dim: int, num_cells: int = 256, depth: int = 3,
              device: torch.device | str = "cpu") -> ValueOperator:
    """``state_value`` from ``in_key`` (PPO's critic)."""
    return ValueOperator(_mlp(in_dim, 1, num_cells=num_cells, depth=depth, device=device), in_keys=[in_key])


class _StateAction(nn.Module):
    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observation, action], -1))


def mlp_qvalue(*, in_key: NestedKey, in_dim: int, action_dim: int, num_cells: int = 256, depth: int = 3,
               device: torch.device | str = "cpu") -> ValueOperator:
    """``state_action_value`` from ``[in_key, action]`` (SAC's Q-function)."""
    net = _StateAction(_mlp(in_dim + action_dim, 1, num_cells=num_cells, depth=depth, device=device))
    return ValueOperator(net, in_keys=[in_key, "action"], out_keys=["state_action_value"])


class FrozenNormPolicy(TensorDictModuleBase):
    """``policy`` reading its input through a ``VecNorm``'s statistics of now, frozen (an ``ObservationNorm``):
    evaluate on an env that writes the raw input with exactly the normalisation the policy trains on."""

    def __init__(self, norm: VecNorm, policy):
        super().__init__()
        self.norm, self.policy = norm.to_observation_norm(), policy
        self.in_keys, self.out_keys = list(self.norm.in_keys), list(policy.out_keys)

    def forward(self, tensordict):
        return self.policy(self.norm(tensordict))
