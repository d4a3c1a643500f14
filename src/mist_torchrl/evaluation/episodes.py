"""Return evaluation in the real env: learned, random and oracle policies."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mist_torchrl import keys
from mist_torchrl.envs.factored import FactoredPOMDPEnv

__all__ = ["OraclePolicy", "average_return", "evaluate_episodes"]


class OraclePolicy(TensorDictModuleBase):
    """Scripted reference policy of a :class:`FactoredPOMDPEnv` (reads ground-truth factors).

    Acts with :meth:`FactoredPOMDPEnv.oracle_action`: plans under the true model, over as many steps as
    the action needs to reach the reward (greedy one-step where it reaches it at once).
    """

    def __init__(self, env: FactoredPOMDPEnv):
        super().__init__()
        self.env = env
        self.in_keys = [keys.STATE_FACTORS]
        self.out_keys = [keys.ACTION]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(keys.ACTION, self.env.oracle_action(tensordict.get(keys.STATE_FACTORS)))
        return tensordict


def _first_episode(values: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
    """Zero ``[N, T, .]`` values after each env's first done (keeps the done step itself)."""
    after_done = (done.cumsum(-2) - done.long()) > 0
    return values.masked_fill(after_done, 0)


@torch.no_grad()
def evaluate_episodes(env: EnvBase, policy=None, *, max_steps: int, seed: int | None = None) -> dict:
    """One episode per batched env with a deterministic policy: return and, where defined, success.

    Args:
        env: batched env; every sub-env runs one episode of at most ``max_steps``.
        policy: tensordict policy, or ``None`` for uniformly random actions.
        max_steps: episode length cap.
        seed: re-seed the env first, so that different policies face the same episodes (and, with
            ``policy=None``, the same random actions, whatever the global RNG state).

    Returns:
        ``{"return": mean return, "success_rate": fraction of episodes with ``"success"`` at any
        step (``None`` if the env has no ``"success"``), "subtask_success": per-subtask fraction
        (``None`` without ``"subtask_success"``)}``.
    """
    if seed is not None:
        env.set_seed(seed)
    # Random actions come from torch's global generator: with a seed, draw them from a fork seeded
    # with it, so the random baseline (and the normalized return) does not depend on what ran before.
    seeded_random = policy is None and seed is not None
    with torch.random.fork_rng(devices=[], enabled=seeded_random):
        if seeded_random:
            torch.manual_seed(seed)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(max_steps=max_steps, policy=policy, break_when_any_done=False,
                                  auto_cast_to_device=True)
    nxt = rollout.get("next")
    done = nxt.get("done")
    out = {"return": _first_episode(nxt.get(keys.REWARD), done).sum(-2).mean().item(),
           "success_rate": None, "subtask_success": None}
    if keys.SUCCESS in nxt.keys():  # noqa: SIM118 (tensordict membership goes through keys())
        hit = _first_episode(nxt.get(keys.SUCCESS), done).any(-2)
        out["success_rate"] = hit.float().mean().item()
    if keys.SUBTASK_SUCCESS in nxt.keys():  # noqa: SIM118 (tensordict membership goes through keys())
        hit = _first_episode(nxt.get(keys.SUBTASK_SUCCESS), done).any(-2)  # [N, K]
        out["subtask_success"] = hit.float().mean(0).tolist()
    return out


@torch.no_grad()
def average_return(env: EnvBase, policy=None, *, max_steps: int, seed: int | None = None) -> float:
    """Mean undiscounted return of one episode per batched env (deterministic policy).

    Args:
        env: batched env; every sub-env runs one episode of at most ``max_steps``.
        policy: tensordict policy, or ``None`` for uniformly random actions.
        max_steps: episode length cap.
        seed: re-seed the env first, so that different policies face the same episodes.
    """
    return evaluate_episodes(env, policy, max_steps=max_steps, seed=seed)["return"]
