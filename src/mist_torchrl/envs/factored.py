"""The built-in factored POMDP: a batched, pure-torch TorchRL env with a known graph.

Dynamics (one step, all factors at once; ``p`` are the factor's parents other
than itself, ``w`` fixed random weights drawn from the spec seed)::

    static factor:            s' = s
    factor that is its own parent:  s' = clip(s + step * tanh(w . p) + noise_std * eps, -1, 1)
    any other factor:         s' = clip(tanh(w . p) + noise_std * eps, -1, 1)

so each factor's next value depends on its listed parents only. The reward is
computed from the next state (it rides with ``("next", "reward")``, as in
TorchRL): ``distance`` gives ``-sqrt(sum_pairs (a - b)^2)``, ``target`` gives
``-||s_R - c||`` for fixed targets ``c``; both depend on every reward parent.
Observations mix all factors: a fixed random two-layer tanh network
(``obs.kind: vector``) or one coloured Gaussian blob per factor, moving along a
fixed random track of a ``size x size`` RGB image (``obs.kind: pixels``).
A hidden factor (``observed: false``) enters that map as 0 (its blob is not drawn)
except while all of its ``reveal`` conditions hold on the current factors and the
step's action (see :attr:`FactoredPOMDPEnv.revealed`): the probing scaffolds
``probe_mass`` and ``probe_switch``, where random actions rarely show it.

The fixed maps come from the spec's ``seed``: ``draws: joint`` (default) from one generator over the whole factor
list, ``draws: per_name`` per entry from the seed and the names involved, so that a factor keeps its dynamics and
its look in every spec of a task sequence (:func:`~mist_torchrl.envs.sequence_specs`).

Ground truth is written under ``"state_factors"`` (the agent never reads it);
:attr:`FactoredPOMDPEnv.mist_factors` is the true MIST set (Definition 1).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from mist_torchrl import keys
from mist_torchrl.envs.spec import FactoredSpec, SpecError, load_spec

__all__ = ["FactoredPOMDPEnv"]

_HIDDEN = 64  # width of the random observation-mixing network
_BLOB_SIGMA = 0.06  # blob radius, as a fraction of the image side
_PER_NAME_REFERENCE_FACTORS = 8  # draws: per_name scales obs_w1 by 2 / sqrt(8) whatever the number of factors


class FactoredPOMDPEnv(EnvBase):
    """Batched factored POMDP whose causal graph is given by a spec.

    Args:
        spec (str, Path, dict or FactoredSpec): the spec (see
            :mod:`mist_torchrl.envs.spec`); a string is a YAML path or a
            built-in name (``"default"``, ``"pixels"``, ``"pair_reach"``,
            ``"pair_lamp"``, the probing scaffolds ``"probe_mass"``, ``"probe_switch"``, the task sequences'
            ``"seq_object_1"`` ... ``"seq_move_3"``, ...).

    Keyword Args:
        num_envs (int): batch size ``N``. Default: 1.
        device (str or torch.device): device of all tensors. Default: ``"cpu"``.
        seed (int, optional): seed of the per-episode randomness (initial
            factors, noise). The fixed maps (transition weights, reward targets,
            observation map) come from the spec's own ``seed``.

    Interventions: reset with chosen factor values through :meth:`reset_with`,
    or pass ``("intervention", "values")`` / ``("intervention", "mask")``
    (``[N, F]`` float / bool) in the reset tensordict. Through a ``TransformedEnv`` pass them as the
    ``intervention=`` keyword of ``reset`` (a tensordict with ``"values"`` / ``"mask"``): TorchRL's
    ``TransformedEnv`` forwards reset keywords to its base env but keeps only the reset and state keys of
    the reset tensordict, so an intervention inside it would be dropped.

    Examples:
        >>> env = FactoredPOMDPEnv("default", num_envs=4)
        >>> td = env.rollout(3)
        >>> td["next", "observation"].shape
        torch.Size([4, 3, 32])
        >>> env.mist_factors
        ('agent_x', 'agent_y', 'goal_x', 'goal_y')
    """

    batch_locked = True

    def __init__(
        self,
        spec: str | Path | Mapping | FactoredSpec = "default",
        *,
        num_envs: int = 1,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.spec_ = load_spec(spec)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self._build_maps()
        self._make_specs()
        self.generator = torch.Generator(device=self.device)
        self._set_seed(self.spec_.seed if seed is None else seed)
        self._factors = torch.zeros(num_envs, self.spec_.num_factors, device=self.device)
        self._steps = torch.zeros(num_envs, dtype=torch.long, device=self.device)

    # ------------------------------------------------------------------ graph
    @property
    def factor_names(self) -> tuple[str, ...]:
        return self.spec_.factor_names

    @property
    def mist_factors(self) -> tuple[str, ...]:
        """True MIST set of Definition 1 (reward parents and their one-step parents)."""
        return self.spec_.mist_factors

    @property
    def mist_mask(self) -> torch.Tensor:
        """Boolean ``[F]`` mask of the MIST factors, in factor order."""
        keep = set(self.mist_factors)
        return torch.tensor([n in keep for n in self.factor_names], device=self.device)

    @property
    def obs_key(self) -> str:
        return keys.PIXELS if self.spec_.obs_kind == "pixels" else keys.OBSERVATION

    # ------------------------------------------------------------------- maps
    def _build_maps(self) -> None:
        spec = self.spec_
        F = spec.num_factors
        drawn = _per_name_draws(spec) if spec.draws == "per_name" else _joint_draws(spec)
        self_parent = torch.zeros(F, dtype=torch.bool)
        step = torch.zeros(F)
        for j, f in enumerate(spec.factors):
            self_parent[j] = f.name in f.factor_parents
            step[j] = f.step
        static = torch.tensor([f.static for f in spec.factors])
        noise_std = torch.tensor([0.0 if f.static else f.noise_std for f in spec.factors])
        init_low = torch.tensor([f.init[0] for f in spec.factors])
        init_high = torch.tensor([f.init[1] for f in spec.factors])
        reward_index = torch.tensor([spec.index(n) for n in spec.reward_parents])
        if spec.reward_kind == "distance":
            pair_a = torch.tensor([spec.index(a) for a, _ in spec.reward_pairs])
            pair_b = torch.tensor([spec.index(b) for _, b in spec.reward_pairs])
            targets = torch.zeros(0)
        else:
            pair_a = pair_b = torch.zeros(0, dtype=torch.long)
            targets = drawn.pop("targets")
            for k, name in enumerate(spec.reward_parents):
                if name in spec.reward_targets:
                    targets[k] = spec.reward_targets[name]
        maps = dict(
            weights=drawn.pop("weights"),
            self_parent=self_parent,
            static=static,
            step=step,
            noise_std=noise_std,
            init_low=init_low,
            init_high=init_high,
            reward_index=reward_index,
            pair_a=pair_a,
            pair_b=pair_b,
            targets=targets,
            **drawn,
        )
        # Reveal gates of hidden factors: condition c reads column source[c] of [factors, action] and belongs to
        # factor owner[c]; a hidden factor shows while all of its conditions hold (never without conditions).
        conditions = [(j, spec.index(src) if not src.startswith("action:") else F + int(src[7:]), lo, hi)
                      for j, f in enumerate(spec.factors) for src, lo, hi in f.reveal]
        maps["observed"] = torch.tensor([f.observed for f in spec.factors])
        maps["reveal_owner"] = torch.zeros(len(conditions), F)
        for c, (j, _, _, _) in enumerate(conditions):
            maps["reveal_owner"][c, j] = 1.0
        maps["reveal_source"] = torch.tensor([c[1] for c in conditions], dtype=torch.long)
        maps["reveal_low"] = torch.tensor([c[2] for c in conditions])
        maps["reveal_high"] = torch.tensor([c[3] for c in conditions])
        maps["has_reveal"] = maps["reveal_owner"].sum(0) > 0
        self._maps = {k: v.to(self.device) for k, v in maps.items()}

    def _make_specs(self) -> None:
        spec, N, F = self.spec_, self.batch_size[0], self.spec_.num_factors
        if spec.obs_kind == "vector":
            obs = Unbounded(shape=(N, spec.obs_dim), device=self.device)
        else:
            S = spec.pixel_size
            obs = Bounded(0, 255, shape=(N, 3, S, S), dtype=torch.uint8, device=self.device)
        self.observation_spec = Composite(
            {
                self.obs_key: obs,
                keys.STATE_FACTORS: Bounded(-1.0, 1.0, shape=(N, F), device=self.device),
            },
            shape=(N,),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(N, spec.action_dim), device=self.device)
        self.reward_spec = Unbounded(shape=(N, 1), device=self.device)
        self.done_spec = Composite(
            {
                "done": Categorical(2, shape=(N, 1), dtype=torch.bool, device=self.device),
                "terminated": Categorical(2, shape=(N, 1), dtype=torch.bool, device=self.device),
                "truncated": Categorical(2, shape=(N, 1), dtype=torch.bool, device=self.device),
            },
            shape=(N,),
        )

    # ------------------------------------------------------------- functions
    def transition_mean(self, factors: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Noise-free next factors, ``[..., F]`` from ``[..., F]`` and ``[..., A]``."""
        m = self._maps
        drive = torch.tanh(torch.cat([factors, action.clamp(-1, 1)], -1) @ m["weights"])
        moved = torch.where(m["self_parent"], factors + m["step"] * drive, drive)
        return torch.where(m["static"], factors, moved.clamp(-1.0, 1.0))

    def reward_fn(self, factors: torch.Tensor) -> torch.Tensor:
        """Reward ``[..., 1]`` of a (next) factor configuration ``[..., F]``."""
        m = self._maps
        if self.spec_.reward_kind == "distance":
            diff = factors[..., m["pair_a"]] - factors[..., m["pair_b"]]
        else:
            diff = factors[..., m["reward_index"]] - m["targets"]
        return -diff.square().sum(-1, keepdim=True).add(1e-12).sqrt()

    def revealed(self, factors: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """Boolean ``[..., F]``: which factors show in the observation of ``factors`` reached by ``action``
        (``None``, as at reset: no action condition holds). Observed factors always show; a hidden one
        while all of its ``reveal`` conditions hold."""
        m = self._maps
        shown = m["observed"].expand(factors.shape)
        if m["reveal_source"].numel() == 0:
            return shown
        if action is None:
            action = torch.full((*factors.shape[:-1], self.spec_.action_dim), float("nan"), device=factors.device)
        value = torch.cat([factors, action.to(factors.dtype).clamp(-1, 1)], -1)[..., m["reveal_source"]]
        failed = ~((value >= m["reveal_low"]) & (value <= m["reveal_high"]))  # NaN (no action) fails
        return shown | (m["has_reveal"] & (failed.to(factors.dtype) @ m["reveal_owner"] == 0))

    def observe(self, factors: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """Observation of factors ``[..., F]`` reached by ``action`` (no observation noise); hidden factors
        enter as 0 unless :meth:`revealed`."""
        m = self._maps
        gate = None
        if self.spec_.hidden_factors:
            gate = self.revealed(factors, action).to(factors.dtype)
            if self.spec_.obs_kind == "vector":
                factors = factors * gate
        if self.spec_.obs_kind == "vector":
            return torch.tanh(factors @ m["obs_w1"] + m["obs_b1"]) @ m["obs_w2"]
        position = (factors + 1.0) / 2.0
        centre = m["track_start"] + position.unsqueeze(-1) * (m["track_end"] - m["track_start"])  # [..., F, 2]
        grid = m["grid"]
        bump_y = torch.exp(-(grid - centre[..., 1:2]).square() / (2 * _BLOB_SIGMA**2))  # [..., F, S]
        bump_x = torch.exp(-(grid - centre[..., 0:1]).square() / (2 * _BLOB_SIGMA**2))
        if gate is not None:
            bump_y = bump_y * gate.unsqueeze(-1)
        image = torch.einsum("...fy,...fx,fc->...cyx", bump_y, bump_x, m["colour"]).clamp(0.0, 1.0)
        return image

    def _observation(self, factors: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        obs = self.observe(factors, action)
        if self.spec_.obs_noise_std > 0:
            obs = obs + self.spec_.obs_noise_std * torch.randn(obs.shape, generator=self.generator, device=self.device)
        if self.spec_.obs_kind == "pixels":
            obs = (obs.clamp(0.0, 1.0) * 255).round().to(torch.uint8)
        return obs

    # -------------------------------------------------------------- env api
    def _reset(self, tensordict: TensorDictBase | None = None, *, intervention: TensorDictBase | None = None,
               **kwargs) -> TensorDictBase:
        N, F = self._factors.shape
        reset = None
        if tensordict is not None:
            reset = tensordict.get("_reset", None)
        reset = torch.ones(N, dtype=torch.bool, device=self.device) if reset is None else reset.reshape(N)
        m = self._maps
        fresh = m["init_low"] + (m["init_high"] - m["init_low"]) * torch.rand(
            N, F, generator=self.generator, device=self.device
        )
        if intervention is None and tensordict is not None and (keys.INTERVENTION, "values") in tensordict.keys(True):
            intervention = tensordict.get(keys.INTERVENTION)
        if intervention is not None:
            values = intervention.get("values").to(self.device).reshape(N, F)
            mask = intervention.get("mask", None)
            mask = torch.ones_like(values, dtype=torch.bool) if mask is None else mask.to(self.device).reshape(N, F)
            if ((values.abs() > 1) & mask).any():
                raise ValueError("intervention values must lie in [-1, 1]")
            fresh = torch.where(mask, values.to(fresh.dtype), fresh)
        self._factors = torch.where(reset.unsqueeze(-1), fresh, self._factors)
        self._steps = torch.where(reset, 0, self._steps)
        false = torch.zeros(N, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                self.obs_key: self._observation(self._factors),
                keys.STATE_FACTORS: self._factors.clone(),
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        m = self._maps
        noise = torch.randn(self._factors.shape, generator=self.generator, device=self.device)
        mean = self.transition_mean(self._factors, action)
        self._factors = torch.where(m["static"], mean, (mean + m["noise_std"] * noise).clamp(-1.0, 1.0))
        self._steps = self._steps + 1
        truncated = (self._steps >= self.spec_.episode_length).unsqueeze(-1)
        return TensorDict(
            {
                self.obs_key: self._observation(self._factors, action),
                keys.STATE_FACTORS: self._factors.clone(),
                keys.REWARD: self.reward_fn(self._factors),
                "done": truncated,
                "terminated": torch.zeros_like(truncated),
                "truncated": truncated.clone(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def sim_state(self) -> dict:
        """The hidden state of the episodes in flight (factor values, step counts, the generator), for a
        checkpoint that continues them exactly (:func:`mist_torchrl.training.checkpoint.collector_state`)."""
        return {"factors": self._factors.clone(), "steps": self._steps.clone(), "generator": self.generator.get_state()}

    def load_sim_state(self, state: Mapping) -> None:
        """Restore :meth:`sim_state`; the batch size must match the one it was taken at."""
        if tuple(state["factors"].shape) != tuple(self._factors.shape):
            raise ValueError(f"sim_state holds factors of shape {tuple(state['factors'].shape)}; this env has "
                             f"{tuple(self._factors.shape)} (num_envs x factors)")
        self._factors = state["factors"].to(self.device).clone()
        self._steps = state["steps"].to(self.device).clone()
        self.generator.set_state(state["generator"])

    def _set_seed(self, seed: int | None) -> None:
        self.generator.manual_seed(0 if seed is None else int(seed))

    def reset_with(self, factors: Mapping[str, float | torch.Tensor]) -> TensorDictBase:
        """Reset every env, setting the named factors to chosen values (an intervention).

        Unnamed factors are drawn as usual. Values are floats or ``[N]`` tensors in ``[-1, 1]``.

        Examples:
            >>> env = FactoredPOMDPEnv("default", num_envs=2)
            >>> td = env.reset_with({"lamp": 0.5})
            >>> td["state_factors"][:, env.factor_names.index("lamp")]
            tensor([0.5000, 0.5000])
        """
        N, F = self._factors.shape
        values = torch.zeros(N, F, device=self.device)
        mask = torch.zeros(N, F, dtype=torch.bool, device=self.device)
        for name, value in factors.items():
            if name not in self.factor_names:
                raise SpecError(f"unknown factor {name!r}; valid factors: {', '.join(self.factor_names)}")
            j = self.factor_names.index(name)
            values[:, j] = torch.as_tensor(value, dtype=values.dtype, device=self.device)
            mask[:, j] = True
        td = TensorDict({(keys.INTERVENTION, "values"): values, (keys.INTERVENTION, "mask"): mask}, self.batch_size)
        return self.reset(td)

    def action_reward_depth(self) -> int | None:
        """Steps from an action to the reward: 1 when an action is a parent of a reward parent, 2 when it
        reaches one through one other factor (action -> heater -> temp), ...; ``None`` if no action
        reaches the reward."""
        spec = self.spec_
        depth = {f.name: 1 for f in spec.factors if f.action_parents and not f.static}
        changed = True
        while changed:
            changed = False
            for f in spec.factors:
                via = [depth[p] + 1 for p in f.factor_parents if p in depth and p != f.name and not f.static]
                if via and min(via) < depth.get(f.name, 10 ** 9):
                    depth[f.name], changed = min(via), True
        reached = [depth[name] for name in spec.reward_parents if name in depth]
        return min(reached) if reached else None

    def oracle_action(self, factors: torch.Tensor, num_candidates: int = 9, *, horizon: int | None = None,
                      population: int = 256, iterations: int = 6) -> torch.Tensor:
        """Scripted reference policy: plans under the true, noise-free model, reading ground-truth factors
        (a reference, not an agent).

        Where the action reaches the reward in one step (:meth:`action_reward_depth` is 1), the action
        maximising the next reward over a ``num_candidates ** action_dim`` grid (capped at 4096). Where it
        reaches the reward only through other factors (action -> heater -> temp, action -> velocity ->
        position), the next reward does not depend on the action and a one-step lookahead acts blindly:
        then a cross-entropy-method planner over ``horizon`` steps (default ``8 * depth``) maximises the
        summed reward, and the first action of the best plan is taken (re-planned every step).
        """
        depth = self.action_reward_depth()
        A = self.spec_.action_dim
        if depth is None or depth <= 1 and horizon is None:
            per_dim = max(2, min(num_candidates, int(round(4096 ** (1.0 / A)))))
            axis = torch.linspace(-1.0, 1.0, per_dim, device=factors.device)
            grid = torch.stack(torch.meshgrid(*([axis] * A), indexing="ij"), -1).reshape(-1, A)  # [K, A]
            expanded = factors.unsqueeze(-2).expand(*factors.shape[:-1], grid.shape[0], factors.shape[-1])
            reward = self.reward_fn(self.transition_mean(expanded, grid.expand(*factors.shape[:-1], *grid.shape)))
            return grid[reward.squeeze(-1).argmax(-1)]
        H = horizon or 8 * depth
        batch = factors.shape[:-1]
        # The planner's own generator: the oracle never moves the global RNG (the agent's exploration stream).
        generator = torch.Generator(device=factors.device).manual_seed(0)
        mean = torch.zeros(*batch, H, A, device=factors.device)
        std = torch.full_like(mean, 0.8)
        elites = max(2, population // 8)
        for _ in range(iterations):
            noise = torch.randn(*batch, population, H, A, generator=generator, device=factors.device)
            plans = (mean.unsqueeze(-3) + std.unsqueeze(-3) * noise).clamp(-1.0, 1.0)  # [..., P, H, A]
            state = factors.unsqueeze(-2).expand(*batch, population, factors.shape[-1])
            total = torch.zeros(*batch, population, device=factors.device)
            for t in range(H):
                state = self.transition_mean(state, plans[..., t, :])
                total = total + self.reward_fn(state).squeeze(-1)
            best = total.topk(elites, dim=-1).indices  # [..., E]
            chosen = plans.gather(-3, best[..., None, None].expand(*best.shape, H, A))
            mean, std = chosen.mean(-3), chosen.std(-3).clamp_min(0.05)
        return mean[..., 0, :]


def _signed(generator: torch.Generator, *shape: int) -> torch.Tensor:
    """Random weights of magnitude in ``[0.5, 1.5)`` and random sign."""
    magnitude = torch.rand(*shape, generator=generator) + 0.5
    sign = torch.where(torch.rand(*shape, generator=generator) < 0.5, -1.0, 1.0)
    return magnitude * sign


def _joint_draws(spec: FactoredSpec) -> dict[str, torch.Tensor]:
    """``draws: joint``: every drawn map from one generator seeded by ``spec.seed``, walking the factor list in
    order (weights, then targets of a ``target`` reward, then the observation map). Adding a factor shifts every
    later draw; kept bit-for-bit as before ``per_name`` existed, since published figures depend on it."""
    g = torch.Generator().manual_seed(spec.seed)
    F, A = spec.num_factors, spec.action_dim
    weights = torch.zeros(F + A, F)  # rows: parent (factors then actions), columns: child
    for j, f in enumerate(spec.factors):
        for p in f.factor_parents:
            i = spec.index(p)
            if i != j:
                weights[i, j] = _signed(g, 1).item()
        for a in f.action_parents:
            weights[F + a, j] = _signed(g, 1).item()
    out = {"weights": weights}
    if spec.reward_kind == "target":
        out["targets"] = torch.rand(len(spec.reward_parents), generator=g) - 0.5
    if spec.obs_kind == "vector":
        out["obs_w1"] = torch.randn(F, _HIDDEN, generator=g) * (2.0 / math.sqrt(F))
        out["obs_b1"] = torch.randn(_HIDDEN, generator=g) * 0.5
        out["obs_w2"] = torch.randn(_HIDDEN, spec.obs_dim, generator=g) / math.sqrt(_HIDDEN)
    else:
        out["track_start"] = torch.rand(F, 2, generator=g) * 0.8 + 0.1
        out["track_end"] = torch.rand(F, 2, generator=g) * 0.8 + 0.1
        out["colour"] = torch.rand(F, 3, generator=g) * 0.7 + 0.3
        out["grid"] = (torch.arange(spec.pixel_size) + 0.5) / spec.pixel_size
    return out


def _named_generator(key: str) -> torch.Generator:
    """A generator seeded by a stable 64-bit hash of ``key`` (not Python's per-process salted ``hash``)."""
    digest = hashlib.blake2b(key.encode(), digest_size=8).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest, "little") >> 1)


def _per_name_draws(spec: FactoredSpec) -> dict[str, torch.Tensor]:
    """``draws: per_name``: each entry from its own generator keyed by the seed and the names involved.

    Keys: ``"{seed}/{child}/{parent}"`` (a transition weight), ``"{seed}/{child}/action:{a}"`` (an action
    weight), ``"{seed}/target/{name}"`` (a drawn reward target), ``"{seed}/obs/{name}"`` (the factor's row of
    ``obs_w1``; pixels: its track and colour) and ``"{seed}/obs"`` (the shared ``obs_b1`` and ``obs_w2``). The
    scale of ``obs_w1`` is fixed at ``2 / sqrt(8)`` (joint: ``2 / sqrt(F)``), so a factor contributes the same
    to the observation in a task with more factors. A factor with the same name and parents thus moves and looks
    the same in every spec with the same seed; a new factor at value 0 leaves a vector observation unchanged.
    """
    seed, F, A = spec.seed, spec.num_factors, spec.action_dim
    weights = torch.zeros(F + A, F)  # rows: parent (factors then actions), columns: child
    for j, f in enumerate(spec.factors):
        for p in f.factor_parents:
            if p != f.name:
                weights[spec.index(p), j] = _signed(_named_generator(f"{seed}/{f.name}/{p}"), 1).item()
        for a in f.action_parents:
            weights[F + a, j] = _signed(_named_generator(f"{seed}/{f.name}/action:{a}"), 1).item()
    out = {"weights": weights}
    if spec.reward_kind == "target":
        out["targets"] = torch.cat([torch.rand(1, generator=_named_generator(f"{seed}/target/{n}")) - 0.5
                                    for n in spec.reward_parents])
    rows = [_named_generator(f"{seed}/obs/{n}") for n in spec.factor_names]
    shared = _named_generator(f"{seed}/obs")
    if spec.obs_kind == "vector":
        scale = 2.0 / math.sqrt(_PER_NAME_REFERENCE_FACTORS)
        out["obs_w1"] = torch.stack([torch.randn(_HIDDEN, generator=g) for g in rows]) * scale
        out["obs_b1"] = torch.randn(_HIDDEN, generator=shared) * 0.5
        out["obs_w2"] = torch.randn(_HIDDEN, spec.obs_dim, generator=shared) / math.sqrt(_HIDDEN)
    else:
        looks = [torch.rand(7, generator=g) for g in rows]  # track start (2), track end (2), colour (3)
        out["track_start"] = torch.stack([x[0:2] for x in looks]) * 0.8 + 0.1
        out["track_end"] = torch.stack([x[2:4] for x in looks]) * 0.8 + 0.1
        out["colour"] = torch.stack([x[4:7] for x in looks]) * 0.7 + 0.3
        out["grid"] = (torch.arange(spec.pixel_size) + 0.5) / spec.pixel_size
    return out
