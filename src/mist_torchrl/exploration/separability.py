"""Segment separability (paper Eq. 5, Appendix C): how well k-step observation segments tell apart two
values of one latent factor under a fixed skill.

For a factor ``s^(n)`` and a skill ``z``, an anchor segment ``o^(v)_{t:t+k}`` is rolled out with the factor
at value ``v``, a positive ``o^(v+)`` is another rollout at the same value, and negatives ``o^(v')`` are
rollouts at other values ``v' in N(v)`` (made by interventions: ``FactoredPOMDPEnv.reset_with``, the
probe scene's variants). Each is encoded, ``x = phi_xi(o_{t:t+k})``, and

    L_cl = E[ -log d(x_v, x_v+) / (d(x_v, x_v+) + sum_{v' in N(v)} d(x_v, x_v')) ],
    d(u, w) = exp(cos(u, w) / tau)                                                   (Eq. 5, tau = 1)

Low ``L_cl`` means the skill's segments reveal the factor: the paper scores skills by it (lower = more
informative) and also trains the encoder (and the exploration policy) on it. With ``tau = 1`` and ``N``
negatives, ``L_cl`` lies in ``[log(1 + N e^{-2}), log(1 + N e^{2})]``; identical segments give ``log(1 + N)``.

Glossary: o^(v) -> ``("segments", "anchor")`` ``[*, k, D]``, o^(v+) -> ``("segments", "positive")``
``[*, k, D]``, {o^(v')} -> ``("segments", "negatives")`` ``[*, N, k, D]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.modules import MLP
from torchrl.objectives import LossModule

from mist_torchrl import keys
from mist_torchrl.exploration._checks import check_choice, check_int, check_module

__all__ = ["SEGMENTS", "SEPARABILITY_REWARD", "SegmentEncoder", "SegmentSeparabilityLoss", "SeparabilityRewardTransform",
           "segment_infonce"]

SEGMENTS = keys.SEGMENTS


def _infonce_logits(anchors, positives, negatives, temperature):
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature!r}")
    if anchors.shape != positives.shape:
        raise ValueError(f"anchors and positives need the same shape, got {tuple(anchors.shape)} and "
                         f"{tuple(positives.shape)}")
    if negatives.ndim != anchors.ndim + 1 or negatives.shape[-1] != anchors.shape[-1] or negatives.shape[-2] < 1:
        raise ValueError(f"negatives must be [*, N, D] with N >= 1 for anchors {tuple(anchors.shape)}, got "
                         f"{tuple(negatives.shape)}")
    positive = F.cosine_similarity(anchors, positives, dim=-1) / temperature  # [*]
    negative = F.cosine_similarity(anchors.unsqueeze(-2), negatives, dim=-1) / temperature  # [*, N]
    return positive, negative


def segment_infonce(anchors: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor,
                    temperature: float = 1.0, *, reduction: str = "mean") -> torch.Tensor:
    """InfoNCE of Eq. 5 with ``d(u, w) = exp(cos(u, w) / temperature)``.

    Args:
        anchors: encodings ``x_v``, ``[*, D]``.
        positives: ``x_v+``, ``[*, D]``.
        negatives: ``x_v'``, ``[*, N, D]`` (``N >= 1``).
        temperature: ``tau > 0``; the paper's ``d = exp(cos)`` is ``tau = 1`` (default).

    Keyword Args:
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per anchor, ``[*]``).

    Examples:
        >>> u = torch.randn(8, 4)
        >>> same = segment_infonce(u, u, u.unsqueeze(-2).expand(8, 3, 4))  # identical segments: log(1 + 3)
        >>> round(same.item(), 4)
        1.3863
    """
    check_choice("reduction", reduction, ("mean", "sum", "none"))
    positive, negative = _infonce_logits(anchors, positives, negatives, temperature)
    loss = torch.logsumexp(torch.cat([positive.unsqueeze(-1), negative], -1), -1) - positive
    return loss if reduction == "none" else loss.mean() if reduction == "mean" else loss.sum()


class SegmentEncoder(nn.Module):
    """``phi_xi``: a k-step observation segment ``[*, k, D]`` -> its encoding ``x [*, out_dim]``.

    An MLP over the flattened segment. The segment length is fixed by the method (k steps under one
    skill), so the MLP sees the whole segment at once and can weigh each step and the differences
    between steps (how a factor changes under the skill) directly; a recurrent encoder would only be
    needed for variable lengths. Defaults follow tab:hparams1 ("contrastive encoder layers 3, hidden
    units 256"): three linear layers, i.e. two hidden layers of 256.

    Args:
        obs_dim: ``D``, features per step.
        segment_length: ``k``.
        out_dim: encoding size.

    Keyword Args:
        hidden (int): width. Default: 256.
        depth (int): hidden layers. Default: 2.

    Examples:
        >>> SegmentEncoder(5, 4, 16, hidden=32)(torch.randn(3, 7, 4, 5)).shape
        torch.Size([3, 7, 16])
    """

    def __init__(self, obs_dim: int, segment_length: int, out_dim: int, *, hidden: int = 256, depth: int = 2):
        super().__init__()
        for name, value in (("obs_dim", obs_dim), ("segment_length", segment_length), ("out_dim", out_dim),
                            ("hidden", hidden), ("depth", depth)):
            check_int(name, value)
        self.obs_dim, self.segment_length, self.out_dim = obs_dim, segment_length, out_dim
        self.net = MLP(in_features=obs_dim * segment_length, out_features=out_dim, num_cells=hidden, depth=depth,
                       activation_class=nn.ELU)

    def forward(self, segments: torch.Tensor) -> torch.Tensor:
        if segments.ndim < 2 or segments.shape[-2:] != (self.segment_length, self.obs_dim):
            raise ValueError(f"segments must be [*, k={self.segment_length}, D={self.obs_dim}], got "
                             f"{tuple(segments.shape)}")
        return self.net(segments.flatten(-2).float())


class SegmentSeparabilityLoss(LossModule):
    """Eq. 5 on segments: encode anchors, positives and negatives with one :class:`SegmentEncoder`, then InfoNCE.

    Args:
        encoder (nn.Module): ``phi_xi``, ``[*, k, D] -> [*, out]`` (e.g. :class:`SegmentEncoder`).

    Keyword Args:
        temperature (float): ``tau`` of ``d = exp(cos / tau)``. Default: 1.0 (the paper's).
        reduction (str): ``"mean"`` (default) or ``"sum"``.

    Returns a ``TensorDict`` with ``loss_separability`` and detached diagnostics: ``separability_accuracy``
    (the positive is the anchor's most similar segment), ``cos_positive``, ``cos_negative`` (means).
    :meth:`scores` gives the per-anchor loss without gradients, for ranking skills (lower = more
    informative).

    Examples:
        >>> loss = SegmentSeparabilityLoss(SegmentEncoder(5, 4, 8, hidden=32))
        >>> batch = TensorDict({("segments", "anchor"): torch.randn(6, 4, 5),
        ...                     ("segments", "positive"): torch.randn(6, 4, 5),
        ...                     ("segments", "negatives"): torch.randn(6, 3, 4, 5)}, [6])
        >>> loss(batch)["loss_separability"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads.

        Attributes:
            anchor (NestedKey): ``o^(v)_{t:t+k}``, ``[*, k, D]``. Defaults to ``("segments", "anchor")``.
            positive (NestedKey): ``o^(v+)_{t:t+k}``, ``[*, k, D]``. Defaults to ``("segments", "positive")``.
            negatives (NestedKey): ``{o^(v')_{t:t+k}}``, ``[*, N, k, D]``. Defaults to ``("segments", "negatives")``.
        """

        anchor: NestedKey = (SEGMENTS, "anchor")
        positive: NestedKey = (SEGMENTS, "positive")
        negatives: NestedKey = (SEGMENTS, "negatives")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys: ClassVar[list[str]] = ["loss_separability", "separability_accuracy", "cos_positive", "cos_negative"]

    def __init__(self, encoder: nn.Module, *, temperature: float = 1.0, reduction: str = "mean"):
        super().__init__()
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}")
        self.encoder = check_module("encoder", encoder)
        self.temperature, self.reduction = float(temperature), check_choice("reduction", reduction, ("mean", "sum"))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _encode(self, tensordict: TensorDictBase):
        keys = self.tensor_keys
        return (self.encoder(tensordict.get(keys.anchor)), self.encoder(tensordict.get(keys.positive)),
                self.encoder(tensordict.get(keys.negatives)))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        anchors, positives, negatives = self._encode(tensordict)
        per_anchor = segment_infonce(anchors, positives, negatives, self.temperature, reduction="none")
        with torch.no_grad():
            positive, negative = _infonce_logits(anchors, positives, negatives, self.temperature)
            accuracy = (positive > negative.max(-1).values).float().mean()
        return TensorDict({
            "loss_separability": self._reduce_loss(per_anchor, tensordict=tensordict),
            "separability_accuracy": accuracy,
            "cos_positive": positive.mean() * self.temperature,
            "cos_negative": negative.mean() * self.temperature,
        }, batch_size=[])

    @torch.no_grad()
    def scores(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Per-anchor ``L_cl`` ``[*]`` (no gradients): a skill's score, lower = more informative."""
        return segment_infonce(*self._encode(tensordict), self.temperature, reduction="none")


SEPARABILITY_REWARD = keys.SEPARABILITY_REWARD


def _pair_index(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For ``n = 2V`` paired rows (row ``j`` and ``V + j`` share the intervened values): each row's positive row
    ``[n]`` and negative rows ``[n, V - 1]`` (the other half's rows at the other values)."""
    if n < 4 or n % 2:
        raise ValueError(f"paired rollouts need an even number of rows >= 4, got {n}")
    v = n // 2
    row = torch.arange(n)
    positive = (row + v) % n
    other = torch.tensor([[j for j in range(v) if j != i] for i in range(v)])  # [V, V-1]
    negatives = torch.cat([other + v, other])  # anchors of the first half take the second half's rows
    return positive, negatives


class SeparabilityRewardTransform(Transform):
    """Eq. 5 as a per-step reward for the exploration policy: how much each k-step segment of a set of paired
    intervention rollouts tells its factor values apart, spread over the segment's steps.

    Input: ``2V`` rollouts ``[2V, T]`` under one skill, rows ``j`` and ``V + j`` reset at the same values of the
    intervened factors (``V`` different values). Each rollout's observations ``o_0 .. o_T`` are cut into
    ``W = T // k`` segments ``o_{wk : wk+k}`` (``k + 1`` observations each); segment ``w`` of row ``i`` is an
    anchor, the same segment of row ``i``'s pair its positive, that of the other half's rows at the other
    ``V - 1`` values its negatives (as :func:`~mist_torchrl.exploration.scoring.intervention_segments`). Its
    score is the InfoNCE log-ratio against ``identical segments``:

        r_{i,w} = log(1 + N) - L_cl(x_{i,w}; x_{pos}, {x_neg})        (0 for identical segments)

    and each of the segment's ``k`` transitions gets ``r_{i,w} / k`` at ``("next", out_key)`` (steps past the
    last whole segment: 0). A skill whose segments separate the values earns up to about
    ``log(1 + N) - log(1 + N e^{-2})`` per segment (``tau = 1``), one whose segments look alike earns 0 or less.

    Follows TorchRL's RND pattern: the transform holds the very encoder a
    :class:`SegmentSeparabilityLoss` trains (:meth:`segments` gives that loss its training sets from the same
    rollouts). The reward needs the whole set of paired rollouts, so the transform relabels collected rollouts
    (``transform(rollouts)``, e.g. before they enter a replay buffer); it cannot score single env steps.

    Args:
        encoder (nn.Module): ``phi_xi``, ``[*, k + 1, D] -> [*, E]`` (e.g. :class:`SegmentEncoder` with
            ``segment_length = k + 1``).
        segment_length (int): ``k``, transitions per segment.

    Keyword Args:
        window (int, optional): cut the segments from the last ``window`` steps of each rollout only
            (``W = window // k`` segments, the last one ending at ``T``; earlier steps get 0), for factors that
            show only after a skill has acted for a while (a mass once the cube is lifted). Default: ``None``
            (the whole rollout, segments from step 0).
        temperature (float): ``tau``. Default: 1.0.
        observation_key (NestedKey): ``o``. Default: ``"observation"``.
        out_key (NestedKey): the reward's key under ``"next"``. Default: ``"separability_reward"``.

    Examples:
        >>> encoder = SegmentEncoder(5, 4, 8, hidden=16)
        >>> rollouts = TensorDict({"observation": torch.randn(4, 6, 5), ("next", "observation"): torch.randn(4, 6, 5)},
        ...                       [4, 6])
        >>> SeparabilityRewardTransform(encoder, 3)(rollouts)["next", "separability_reward"].shape
        torch.Size([4, 6, 1])
    """

    def __init__(self, encoder: nn.Module, segment_length: int, *, window: int | None = None,
                 temperature: float = 1.0, observation_key: NestedKey = "observation",
                 out_key: NestedKey = SEPARABILITY_REWARD):
        check_module("encoder", encoder)
        check_int("segment_length", segment_length)
        if window is not None:
            check_int("window", window, segment_length)
        self.window = window
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature!r}")
        super().__init__(in_keys=[observation_key], out_keys=[out_key])
        self.encoder, self.segment_length, self.temperature = encoder, segment_length, float(temperature)
        self.observation_key, self.out_key = observation_key, out_key

    def _span(self, steps: int) -> tuple[int, int]:
        """``(first step, number of segments)`` of a rollout of ``steps`` steps."""
        k = self.segment_length
        span = steps if self.window is None else min(self.window, steps)
        w = span // k
        if w < 1:
            raise ValueError(f"rollouts of {steps} steps hold no segment of segment_length={k}")
        return (0 if self.window is None else steps - w * k), w

    def _windows(self, rollouts: TensorDictBase) -> torch.Tensor:
        """``[2V, W, k + 1, D]``: each rollout's whole segments (in its last ``window`` steps)."""
        if rollouts.ndim != 2:
            raise ValueError(f"rollouts must be [2V, T], got batch size {tuple(rollouts.batch_size)}")
        first = rollouts.get(self.observation_key)[:, :1]
        obs = torch.cat([first, rollouts.get(("next", self.observation_key))], 1).float()  # [2V, T + 1, D]
        k = self.segment_length
        start, w = self._span(obs.shape[1] - 1)
        return torch.stack([obs[:, start + i * k:start + i * k + k + 1] for i in range(w)], 1)

    def segments(self, rollouts: TensorDictBase) -> TensorDict:
        """Eq. 5's training sets from paired rollouts: ``[W, 2V]`` anchors / positives / negatives under
        ``("segments", ...)``, for :class:`SegmentSeparabilityLoss`."""
        windows = self._windows(rollouts).transpose(0, 1)  # [W, 2V, k + 1, D]
        positive, negatives = _pair_index(windows.shape[1])
        return TensorDict({(SEGMENTS, "anchor"): windows, (SEGMENTS, "positive"): windows[:, positive],
                           (SEGMENTS, "negatives"): windows[:, negatives]}, windows.shape[:2])

    @torch.no_grad()
    def segment_scores(self, rollouts: TensorDictBase) -> torch.Tensor:
        """``r_{i,w}`` ``[2V, W]``: each segment's log-ratio against identical segments."""
        parameter = next(self.encoder.parameters(), None)
        windows = self._windows(rollouts)
        if parameter is not None:
            windows = windows.to(parameter.device)
        x = self.encoder(windows)  # [2V, W, E]
        positive, negatives = _pair_index(x.shape[0])
        loss = segment_infonce(x, x[positive], x[negatives].transpose(1, 2), self.temperature, reduction="none")
        return (math.log(1 + negatives.shape[-1]) - loss).to(rollouts.device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the per-step reward ``[2V, T, 1]`` of a set of paired rollouts."""
        scores = self.segment_scores(tensordict)  # [2V, W]
        k = self.segment_length
        steps = tensordict.shape[1]
        start, w = self._span(steps)
        reward = torch.zeros(tensordict.shape[0], steps, 1, device=scores.device)
        reward[:, start:start + w * k, 0] = scores.repeat_interleave(k, 1) / k
        tensordict.set(("next", self.out_key), reward)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("SeparabilityRewardTransform scores whole sets of paired rollouts: apply it to the "
                           "collected rollouts (transform(rollouts)), not as a step transform of an env")

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        reward_spec[self.out_key] = Unbounded((*reward_spec.shape, 1), device=reward_spec.device, dtype=torch.float32)
        return reward_spec
