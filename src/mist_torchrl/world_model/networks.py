"""The small networks :func:`~mist_torchrl.world_model.make_dreamer_v3` composes around TorchRL's DreamerV3 modules:
the vector observation codec, the actor head, and a keyed module cheaper than ``TensorDictModule`` per call."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import DreamerV3MLP
from torchrl.objectives import symexp, symlog

__all__ = ["DreamerActorNet", "KeyedModule", "VectorDecoder", "VectorEncoder"]


class VectorEncoder(nn.Module):
    """``DreamerV3MLP`` on symlog-squashed vector observations."""

    def __init__(self, in_features: int, out_features: int, *, depth: int, num_cells: int, norm_eps: float):
        super().__init__()
        self.mlp = DreamerV3MLP(in_features, out_features, depth=depth, num_cells=num_cells, norm_eps=norm_eps)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.mlp(symlog(observation))


class VectorDecoder(nn.Module):
    """``DreamerV3MLP`` predicting symlog observations, decoded with ``symexp``."""

    def __init__(self, in_features: int, out_features: int, *, depth: int, num_cells: int, norm_eps: float):
        super().__init__()
        self.mlp = DreamerV3MLP(in_features, out_features, depth=depth, num_cells=num_cells, norm_eps=norm_eps)

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return symexp(self.mlp(state, belief))


class DreamerActorNet(nn.Module):
    """Gaussian actor head: ``(state, belief) -> (loc, scale)`` with a bounded scale."""

    def __init__(
        self, in_features: int, action_dim: int, *, depth: int, num_cells: int, norm_eps: float,
        min_std: float, max_std: float,
    ):
        super().__init__()
        self.backbone = DreamerV3MLP(
            in_features, 2 * action_dim, depth=depth, num_cells=num_cells, outscale=0.01, norm_eps=norm_eps
        )
        self.action_dim, self.min_std, self.max_std = action_dim, min_std, max_std

    def forward(self, state: torch.Tensor, belief: torch.Tensor):
        loc, scale = self.backbone(state, belief).split(self.action_dim, -1)
        return loc, (self.max_std - self.min_std) * torch.sigmoid(scale + 2.0) + self.min_std


class KeyedModule(TensorDictModuleBase):
    """``TensorDictModule`` for a network of tensors in, tensors out: reads ``in_keys``, writes ``out_keys``.

    Writes its outputs with ``tensordict.set`` directly: ``TensorDictModule`` passes every output through
    ``TensorDict.from_any``, which in tensordict 0.14 looks the ``pandas`` package up on the import path
    (``importlib.util.find_spec``) for each plain tensor when pandas is not installed: 35-65 us per
    output measured on 2 CPU cores, as much as the actor head itself on 8 envs.

    An output key ``"_"`` drops that output, as in ``TensorDictModule``.
    """

    def __init__(self, module: nn.Module, *, in_keys: list, out_keys: list):
        super().__init__()
        self.module, self.in_keys = module, list(in_keys)
        self._targets = list(out_keys)
        self.out_keys = [k for k in self._targets if k != "_"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        outputs = self.module(*(tensordict.get(k) for k in self.in_keys))
        if isinstance(outputs, torch.Tensor):
            outputs = (outputs,)
        for key, value in zip(self._targets, outputs, strict=True):
            if key != "_":
                tensordict.set(key, value)
        return tensordict
