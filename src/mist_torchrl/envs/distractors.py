"""Irrelevant processes added to any suite's observations: a TorchRL ``Transform``.

:class:`DistractorTransform` runs ``k`` processes next to the env, none of which affects the
reward or the simulator:

* random walks: ``x' = clip(x + step_std * eps, -1, 1)``;
* uncontrollable oscillators: ``x_t = sin(omega * t + phase)``, ``omega`` and ``phase`` drawn per episode;
* controllable but irrelevant variables: ``x' = clip(x + control_gain * a_j, -1, 1)``, driven by
  action coordinate ``j = i mod action_dim``.

Their values are shown to the agent and written to the ground truth: appended to
``"state_factors"`` (names ``distractor/walk0``, ``distractor/osc0``, ``distractor/ctrl0``, ...)
so probes can score them, and, in the observation,

* ``mode="append"``: concatenated to the state vector ``[obs, x]``;
* ``mode="mix"``: ``[obs, x]`` rotated by a fixed random orthogonal matrix (every coordinate
  mixes task and distractor);
* pixels (any mode): each process moves a white 3x3 marker left-right along its own row band at
  the bottom of the image.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from mist_torchrl import keys

__all__ = ["DistractorTransform"]


class DistractorTransform(Transform):
    """Append (or mix) irrelevant processes to the observation of any batched env.

    Keyword Args:
        random_walks: number of random-walk processes.
        oscillators: number of uncontrollable oscillators.
        controllable: number of controllable-but-irrelevant variables.
        mode: ``"append"`` or ``"mix"`` (state observations; pixels always draw markers).
        obs_key: the observation to change (``"observation"`` or ``"pixels"``).
        step_std: random-walk step size.
        control_gain: how far one unit of action moves a controllable variable per step.
        omega_range: oscillator angular frequencies (per step) are drawn uniformly from it.
        seed: seed of the processes' randomness and of the mixing matrix.

    Examples:
        >>> from mist_torchrl.envs import make_env
        >>> env = make_env("factored", task="default", num_envs=2,
        ...                transforms=[DistractorTransform(random_walks=2, oscillators=1, controllable=1)])
        >>> env.rollout(3)["observation"].shape
        torch.Size([2, 3, 36])
    """

    def __init__(
        self,
        *,
        random_walks: int = 0,
        oscillators: int = 0,
        controllable: int = 0,
        mode: str = "append",
        obs_key: str = keys.OBSERVATION,
        step_std: float = 0.1,
        control_gain: float = 0.1,
        omega_range: tuple[float, float] = (0.05, 0.5),
        seed: int = 0,
    ):
        counts = {"random_walks": random_walks, "oscillators": oscillators, "controllable": controllable}
        for name, value in counts.items():
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        if sum(counts.values()) == 0:
            raise ValueError("DistractorTransform needs at least one process (random_walks, oscillators, controllable)")
        if mode not in ("append", "mix"):
            raise ValueError(f"mode must be 'append' or 'mix', got {mode!r}")
        if obs_key not in (keys.OBSERVATION, keys.PIXELS):
            raise ValueError(f"obs_key must be {keys.OBSERVATION!r} or {keys.PIXELS!r}, got {obs_key!r}")
        if not step_std >= 0 or not control_gain >= 0:
            raise ValueError("step_std and control_gain must be >= 0")
        super().__init__(in_keys=[obs_key, keys.STATE_FACTORS], out_keys=[obs_key, keys.STATE_FACTORS])
        self.counts = (random_walks, oscillators, controllable)
        self.num = sum(self.counts)
        self.mode, self.obs_key = mode, obs_key
        self.step_std, self.control_gain, self.omega_range = step_std, control_gain, omega_range
        self.generator = torch.Generator().manual_seed(seed)
        self._mix_seed = seed
        self._x = self._omega = self._phase = self._t = None
        self._mix: torch.Tensor | None = None

    @property
    def factor_names(self) -> list[str]:
        w, o, c = self.counts
        return ([f"distractor/walk{i}" for i in range(w)] + [f"distractor/osc{i}" for i in range(o)]
                + [f"distractor/ctrl{i}" for i in range(c)])

    # ------------------------------------------------------------------ processes
    def _rand(self, shape, low=0.0, high=1.0):
        return low + (high - low) * torch.rand(shape, generator=self.generator)

    def _fresh(self, batch: torch.Size):
        w, o, c = self.counts
        x = torch.cat([self._rand((*batch, w), -1, 1), torch.zeros(*batch, o), self._rand((*batch, c), -1, 1)], -1)
        omega = self._rand((*batch, o), *self.omega_range)
        phase = self._rand((*batch, o), 0, 2 * math.pi)
        x[..., w:w + o] = torch.sin(phase)
        return x, omega, phase

    def _advance(self, action: torch.Tensor) -> None:
        w, o, c = self.counts
        x = self._x.clone()
        x[..., :w] = (x[..., :w] + self.step_std * torch.randn(x[..., :w].shape, generator=self.generator)).clamp(-1, 1)
        self._t = self._t + 1
        x[..., w:w + o] = torch.sin(self._omega * self._t + self._phase)
        if c:
            a = action.detach().float().cpu().reshape(*x.shape[:-1], -1).clamp(-1, 1)
            drive = a[..., torch.arange(c) % a.shape[-1]]
            x[..., w + o:] = (x[..., w + o:] + self.control_gain * drive).clamp(-1, 1)
        self._x = x

    # ------------------------------------------------------------------ writing
    def _mixing(self, dim: int) -> torch.Tensor:
        if self._mix is None or self._mix.shape[0] != dim:
            g = torch.Generator().manual_seed(self._mix_seed + 7919)
            q, r = torch.linalg.qr(torch.randn(dim, dim, generator=g))
            self._mix = q * torch.sign(torch.diagonal(r))
        return self._mix

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        x = self._x.to(td.device) if td.device is not None else self._x
        obs = td.get(self.obs_key)
        if self.obs_key == keys.PIXELS:
            td.set(self.obs_key, self._draw(obs, x))
        else:
            joined = torch.cat([obs, x.to(obs.dtype)], -1)
            if self.mode == "mix":
                joined = joined @ self._mixing(joined.shape[-1]).to(joined)
            td.set(self.obs_key, joined)
        factors = td.get(keys.STATE_FACTORS)
        td.set(keys.STATE_FACTORS, torch.cat([factors, x.to(factors.dtype)], -1))
        return td

    def _draw(self, pixels: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        pixels = pixels.clone()  # [*B, C, H, W]
        H, W = pixels.shape[-2:]
        band = max(3, H // (4 * self.num))
        cols = ((x + 1) / 2 * (W - 3)).round().long().clamp(0, W - 3).to(pixels.device)  # [*B, k]
        grid = torch.arange(W, device=pixels.device)
        for i in range(self.num):
            top = H - band * (self.num - i)
            if top < 0:
                break
            pixels[..., top:top + band, :] = 0
            on = (grid >= cols[..., i:i + 1]) & (grid < cols[..., i:i + 1] + 3)  # [*B, W]
            mid = top + (band - 3) // 2
            pixels[..., mid:mid + 3, :] = torch.where(on[..., None, None, :], 255, pixels[..., mid:mid + 3, :])
        return pixels

    # ------------------------------------------------------------------ checkpoints
    def sim_state(self) -> dict:
        """The distractors' state in flight and the generator (see ``FactoredPOMDPEnv.sim_state``)."""
        held = {k: getattr(self, k) for k in ("_x", "_omega", "_phase", "_t")}
        return {"generator": self.generator.get_state(),
                **{k: v.clone() for k, v in held.items() if v is not None}}

    def load_sim_state(self, state) -> None:
        """Restore :meth:`sim_state`."""
        self.generator.set_state(state["generator"])
        for k in ("_x", "_omega", "_phase", "_t"):
            setattr(self, k, state[k].clone() if k in state else None)

    # ------------------------------------------------------------------ TorchRL hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        fresh, omega, phase = self._fresh(batch)
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if self._x is None or self._x.shape[:-1] != batch or reset is None:
            self._x, self._omega, self._phase = fresh, omega, phase
            self._t = torch.zeros(*batch, 1).expand(*batch, self.counts[1]).clone()
        else:
            r = reset.reshape(*batch, -1).any(-1).cpu().unsqueeze(-1)
            self._x = torch.where(r, fresh, self._x)
            self._omega = torch.where(r, omega, self._omega)
            self._phase = torch.where(r, phase, self._phase)
            self._t = torch.where(r, torch.zeros_like(self._t), self._t)
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._advance(tensordict.get(keys.ACTION))
        return self._write(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        factors = observation_spec[keys.STATE_FACTORS]
        observation_spec[keys.STATE_FACTORS] = Unbounded(
            (*factors.shape[:-1], factors.shape[-1] + self.num), device=factors.device, dtype=factors.dtype
        )
        if self.obs_key == keys.OBSERVATION:
            obs = observation_spec[self.obs_key]
            observation_spec[self.obs_key] = Unbounded(
                (*obs.shape[:-1], obs.shape[-1] + self.num), device=obs.device, dtype=obs.dtype
            )
        return observation_spec
