"""Plan2Explore's ensemble disagreement (Sekar et al., 2020, https://arxiv.org/abs/2005.05960) as one module.

``K`` one-step dynamics heads ``g_k(x, a) -> y'`` are stored as batched weights (``[K, in, out]`` per layer)
and evaluated for all members in one call (``torch.einsum`` over the member dimension, no Python loop),
so the curriculum can reuse the same module for task disagreement: :class:`EnsembleMLP` knows nothing of
world models, only ``in_dim -> out_dim``.

The intrinsic reward is the disagreement of the members, ``Var_k[g_k(x, a)]`` averaged over the output
dimensions (:func:`disagreement`). Members differ by their independent initialisation only (no bootstrap
masks): every member fits the same batch (:class:`EnsembleLoss`), as in Plan2Explore.

What ``x`` and ``y'`` are is the caller's choice of keys. In the probing table
(:mod:`~mist_torchrl.exploration.phase`) ``x`` is the raw observation and the target the next
observation by default, as DIAYN / METRA's networks read there; with ``DisagreementExplorer(latent=...)``
(:class:`~mist_torchrl.exploration.latent.WorldModelLatent` in the env) ``x`` is the world model's ``[s, h]``
and the target the next one, the paper's latent version, through these classes' keys.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from mist_torchrl import keys
from mist_torchrl.exploration._checks import check_int, check_module
from mist_torchrl.exploration.rewards import SkillRewardTransform
from mist_torchrl.exploration.skills import INTRINSIC_REWARD

__all__ = ["DisagreementRewardTransform", "EnsembleLoss", "EnsembleMLP", "disagreement"]


class EnsembleMLP(nn.Module):
    """``members`` MLPs ``in_dim -> out_dim`` with ``depth`` hidden layers of ``hidden`` units (ELU), evaluated
    in one batched call.

    Keyword Args:
        in_dim, out_dim (int): input and output features.
        members (int): ``K`` >= 1.
        hidden (int): hidden width. depth (int): hidden layers (>= 0; 0 is a linear map).

    ``forward(x)``: ``x [*batch, in_dim]`` (the same input for every member; ``per_member=True``:
    ``[K, *batch, in_dim]``, one input per member) gives ``[K, *batch, out_dim]``. Each member is initialised as ``nn.Linear`` would be,
    independently. :meth:`member` returns member ``k`` as a plain ``nn.Sequential`` (a copy of its weights).

    Examples:
        >>> ens = EnsembleMLP(in_dim=6, out_dim=3, members=5, hidden=32, depth=2)
        >>> ens(torch.randn(10, 6)).shape
        torch.Size([5, 10, 3])
    """

    def __init__(self, *, in_dim: int, out_dim: int, members: int = 5, hidden: int = 256, depth: int = 2):
        super().__init__()
        check_int("in_dim", in_dim)
        check_int("out_dim", out_dim)
        check_int("members", members)
        check_int("hidden", hidden)
        check_int("depth", depth, 0)
        self.in_dim, self.out_dim, self.members, self.hidden, self.depth = in_dim, out_dim, members, hidden, depth
        dims = [in_dim, *([hidden] * depth), out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(dims):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default init (kaiming_uniform(a=sqrt 5) and its bias)
            self.weights.append(nn.Parameter(torch.empty(members, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, fan_out).uniform_(-bound, bound)))
        self.activation = nn.ELU()

    def forward(self, x: torch.Tensor, *, per_member: bool = False) -> torch.Tensor:
        """``per_member=False``: ``x [*batch, in_dim]`` is every member's input; ``True``: ``x [K, *batch, in_dim]``
        and member ``k`` reads ``x[k]``. Returns ``[K, *batch, out_dim]``."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"expected [..., {self.in_dim}] inputs, got {tuple(x.shape)}")
        if per_member and (x.ndim < 2 or x.shape[0] != self.members):
            raise ValueError(f"per_member inputs must be [members={self.members}, ..., {self.in_dim}], "
                             f"got {tuple(x.shape)}")
        h, last = x, len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            pattern = "...i,kio->k...o" if i == 0 and not per_member else "k...i,kio->k...o"
            h = torch.einsum(pattern, h, w)  # [K, *batch, out]: all members in one call
            h = h + b.reshape(self.members, *([1] * (h.ndim - 2)), -1)
            if i < last:
                h = self.activation(h)
        return h

    def member(self, k: int) -> nn.Sequential:
        """Member ``k`` as ``nn.Sequential`` of ``nn.Linear`` / ``nn.ELU`` (copied weights)."""
        layers: list[nn.Module] = []
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            linear = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                linear.weight.copy_(w[k].T)
                linear.bias.copy_(b[k])
            layers.append(linear)
            if i < len(self.weights) - 1:
                layers.append(nn.ELU())
        return nn.Sequential(*layers).to(self.weights[0].device)


def disagreement(predictions: torch.Tensor) -> torch.Tensor:
    """``[K, *batch, D] -> [*batch]``: the variance over members (dim 0, population variance), averaged over
    the last (output) dimension. 0 when all members agree."""
    if predictions.ndim < 2:
        raise ValueError(f"predictions must be [K, *batch, D], got {tuple(predictions.shape)}")
    return predictions.var(0, unbiased=False).mean(-1)


def _features(tensordict: TensorDictBase, in_keys: Sequence[NestedKey]) -> torch.Tensor:
    return torch.cat([tensordict.get(k).float() for k in in_keys], -1)


class EnsembleLoss(LossModule):
    """Fit every member of an :class:`EnsembleMLP` to the target by mean squared error (all members on the same
    batch; they differ by their independent initialisation, no bootstrap masks).

    Args:
        ensemble (EnsembleMLP): the same instance the :class:`DisagreementRewardTransform` holds.

    Keyword Args:
        in_keys (sequence of NestedKey): concatenated (in order) into the members' input.
            Default: ``["observation", "action"]``.
        target_key (NestedKey): the regression target. Default: ``("next", "observation")``.

    Returns ``loss_ensemble`` (MSE summed over members, mean over batch and dims: each member gets the
    gradient of its own MSE) and the detached ``disagreement`` (batch mean) and ``ensemble_mse`` (mean).

    Examples:
        >>> ens = EnsembleMLP(in_dim=5, out_dim=3, members=4, hidden=16, depth=1)
        >>> loss = EnsembleLoss(ens)
        >>> batch = TensorDict({"observation": torch.randn(8, 3), "action": torch.randn(8, 2),
        ...                     ("next", "observation"): torch.randn(8, 3)}, [8])
        >>> sorted(loss(batch).keys())
        ['disagreement', 'ensemble_mse', 'loss_ensemble']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads.

        Attributes:
            target (NestedKey): the regression target. Defaults to ``("next", "observation")``.
        """

        target: NestedKey = ("next", keys.OBSERVATION)

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys: ClassVar[list[str]] = ["loss_ensemble", "disagreement", "ensemble_mse"]

    def __init__(self, ensemble: EnsembleMLP, *, in_keys: Sequence[NestedKey] = (keys.OBSERVATION, keys.ACTION),
                 target_key: NestedKey = ("next", keys.OBSERVATION)):
        super().__init__()
        check_module("ensemble", ensemble, EnsembleMLP)
        self.ensemble = ensemble
        self.feature_keys = list(in_keys)
        self.set_keys(target=target_key)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = _features(tensordict, self.feature_keys)
        target = tensordict.get(self.tensor_keys.target).float()
        predictions = self.ensemble(x)  # [K, *batch, D]
        mse = (predictions - target.unsqueeze(0)).pow(2).mean(tuple(range(1, predictions.ndim)))  # [K]
        with torch.no_grad():
            spread = disagreement(predictions).mean()
        return TensorDict({"loss_ensemble": mse.sum(), "disagreement": spread, "ensemble_mse": mse.detach().mean()},
                          batch_size=[])


class DisagreementRewardTransform(SkillRewardTransform):
    """Write Plan2Explore's reward, the ensemble's disagreement at ``(s_t, a_t)``, at ``("next", "intrinsic_reward")``.

    It follows :class:`~mist_torchrl.exploration.rewards.SkillRewardTransform` (the RND pattern: it holds the
    instance :class:`EnsembleLoss` trains, and ``transform(batch)`` relabels replayed transitions), with the
    action in the place of the skill: the reward is a function of the step's root ``observation`` and
    ``action``; the next observation is not read.

    Args:
        ensemble (EnsembleMLP): shared with the loss, not copied; its input is ``[observation, action]``.

    Keyword Args:
        observation_key (NestedKey): the features. Default: ``"observation"``.
        action_key (NestedKey): Default: ``"action"``.
        out_key (NestedKey): Default: ``"intrinsic_reward"`` (added to the reward spec, ``[*batch, 1]``).
    """

    def __init__(self, ensemble: EnsembleMLP, *, observation_key: NestedKey = keys.OBSERVATION,
                 action_key: NestedKey = keys.ACTION, out_key: NestedKey = INTRINSIC_REWARD):
        check_module("ensemble", ensemble, EnsembleMLP)
        super().__init__(ensemble, observation_key=observation_key, skill_key=action_key, out_key=out_key)
        self.ensemble = ensemble

    def skill_reward(self, observation, next_observation, skill):  # skill: the action (see the class doc)
        return disagreement(self.ensemble(torch.cat([observation, skill], -1)))
