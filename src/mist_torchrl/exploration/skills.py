"""The skill prior p(z) = Unif(S^{d-1}) and a ``Transform`` that carries a skill in the tensordict.

Paper Section 3.2 (Eq. 4): skills ``z`` are drawn from a uniform distribution on the unit hypersphere
(a von Mises-Fisher distribution with concentration 0) and held for ``k`` steps; the skill-conditioned
policy ``pi(a | s, z)`` reads it next to the observation.

Sampling (Muller, 1959): ``g ~ N(0, I_d)``, ``z = g / ||g||_2`` is uniform on ``S^{d-1}``, and

    log p(z) = -log |S^{d-1}| = log Gamma(d / 2) - log 2 - (d / 2) log pi      (the same for every z).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from mist_torchrl import keys
from mist_torchrl.exploration._checks import check_int

__all__ = [
    "INTRINSIC_REWARD",
    "SKILL",
    "SKILL_DIM",
    "SKILL_STEPS",
    "SkillTransform",
    "sample_skills",
    "skill_log_prior",
]

SKILL, SKILL_STEPS, INTRINSIC_REWARD = keys.SKILL, keys.SKILL_STEPS, keys.INTRINSIC_REWARD
SKILL_DIM = 8
"""Default d_z. The paper's hyperparameter tables (tab:hparams1/2) do not state the skill dimension."""


def sample_skills(
    n: int | Sequence[int],
    dim: int,
    generator: torch.Generator | None = None,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Draw skills uniformly on the unit hypersphere ``S^{dim-1}``: ``z = g / ||g||``, ``g ~ N(0, I)``.

    Args:
        n: how many skills (an int) or a batch shape.
        dim: ``d_z``, at least 2.
        generator: random stream to draw from (default: the global one). The draw is made on the
            generator's device and moved to ``device``.

    Keyword Args:
        device: where the result lives (default: the generator's device, else CPU).
        dtype: floating dtype. Default: float32.

    Returns:
        ``[*n, dim]`` tensor of unit vectors.

    Examples:
        >>> z = sample_skills(5, 3)
        >>> z.shape, bool(torch.allclose(z.norm(dim=-1), torch.ones(5)))
        (torch.Size([5, 3]), True)
    """
    shape = (n,) if isinstance(n, int) and not isinstance(n, bool) else tuple(n)
    if any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in shape):
        raise ValueError(f"n must be a non-negative int or a shape of them, got {n!r}")
    check_int("dim", dim, 2)
    draw_device = generator.device if generator is not None else (device if device is not None else "cpu")
    precision = torch.float64 if dtype == torch.float64 else torch.float32  # normalise in full precision
    g = torch.randn(*shape, dim, generator=generator, device=draw_device, dtype=precision)
    z = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return z.to(device=device if device is not None else draw_device, dtype=dtype)


def skill_log_prior(dim: int) -> float:
    """``log p(z)`` of the uniform prior on ``S^{dim-1}``: ``-log |S^{dim-1}|`` (a constant)."""
    check_int("dim", dim, 2)
    return math.lgamma(dim / 2) - math.log(2.0) - (dim / 2) * math.log(math.pi)


class SkillTransform(Transform):
    """Write a skill ``z ~ Unif(S^{d-1})`` into the observation, drawn at reset and every ``every`` steps.

    The skill is held for ``every`` consecutive observations (and so the ``every`` actions taken from
    them), then redrawn: with ``every=3`` the observations ``o_0, o_1, o_2`` carry ``z_A`` and ``o_3``
    carries a fresh ``z_B``. The step counter lives in the tensordict (``("skill_state", "steps")``),
    part of the observation spec like TorchRL's per-env recurrent states, so collectors carry it and a
    partial reset (``"_reset"``) redraws the skill of the envs that reset and only those.

    Keyword Args:
        dim (int): ``d_z``. Default: :data:`SKILL_DIM` (8; the paper does not state it).
        every (int, optional): ``k``, the steps a skill is held. ``None`` (default): one skill per
            episode, redrawn only at reset (DIAYN's choice).
        skill_key (NestedKey): where ``z`` is written. Default: ``"skill"``.
        steps_key (NestedKey): the per-env step counter. Default: ``("skill_state", "steps")``.
        generator (torch.Generator, optional): random stream of the draws (default: the global one).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from mist_torchrl.envs import FactoredPOMDPEnv
        >>> env = TransformedEnv(FactoredPOMDPEnv("default", num_envs=2), SkillTransform(dim=4, every=3))
        >>> td = env.rollout(4)
        >>> td["skill"].shape
        torch.Size([2, 4, 4])
        >>> bool((td["skill"][:, 0] == td["skill"][:, 2]).all()), bool((td["skill"][:, 2] == td["skill"][:, 3]).all())
        (True, False)
    """

    def __init__(
        self,
        *,
        dim: int = SKILL_DIM,
        every: int | None = None,
        skill_key: NestedKey = SKILL,
        steps_key: NestedKey = SKILL_STEPS,
        generator: torch.Generator | None = None,
    ):
        check_int("dim", dim, 2)
        if every is not None:
            check_int("every", every)
        super().__init__(in_keys=[], out_keys=[skill_key, steps_key])
        self.dim, self.every = dim, every
        self.skill_key, self.steps_key = skill_key, steps_key
        self.generator = generator

    def _draw(self, batch: torch.Size, device) -> torch.Tensor:
        return sample_skills(tuple(batch), self.dim, self.generator, device=device)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # Every row is drawn here; on a partial reset TorchRL keeps the rows that did not reset
        # (``_update_during_reset`` merges by the ``"_reset"`` mask), so their skill carries on.
        batch, device = tensordict_reset.batch_size, tensordict_reset.device
        tensordict_reset.set(self.skill_key, self._draw(batch, device))
        tensordict_reset.set(self.steps_key, torch.zeros(*batch, 1, dtype=torch.int64, device=device))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        skill = tensordict.get(self.skill_key)
        steps = tensordict.get(self.steps_key) + 1
        if self.every is not None:
            redraw = steps >= self.every  # [*batch, 1]
            if redraw.any():
                skill = torch.where(redraw, self._draw(next_tensordict.batch_size, skill.device), skill)
                steps = torch.where(redraw, torch.zeros_like(steps), steps)
        next_tensordict.set(self.skill_key, skill.clone())
        next_tensordict.set(self.steps_key, steps)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("SkillTransform keeps per-episode state: append it to an env; it cannot be applied "
                           "to a lone tensordict")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch, device = observation_spec.shape, observation_spec.device
        observation_spec[self.skill_key] = Unbounded((*batch, self.dim), device=device, dtype=torch.float32)
        observation_spec[self.steps_key] = Unbounded((*batch, 1), device=device, dtype=torch.int64)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dim={self.dim}, every={self.every}, skill_key={self.skill_key!r})"
