"""Collecting exploration data: TorchRL ``Collector`` runs and rollouts from a reset, stored as one method's
:class:`ExplorationData` (``[num_envs, time]`` batches with trajectory ids kept distinct across sources).

Every part of the probing table and of ``mist_dreamer.py``'s probing phase collects through here: the methods'
collection (:func:`collect`), the intervention rollouts of MIST's scoring and of the separability rounds
(:func:`rollout_policy`, stored by :func:`_store`) and the probes' fresh rollouts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mist_torchrl import keys
from mist_torchrl.training.replay import TRAJ_KEY

__all__ = ["ExplorationData", "collect", "rollout_policy"]


class ExplorationData:
    """The collected batches ``[num_envs, time]`` of one method, with trajectory ids kept distinct across
    sources (each collector numbers its trajectories from 0)."""

    def __init__(self, batches: Sequence[TensorDictBase] = (), next_traj: int = 0):
        self.batches, self.next_traj = list(batches), int(next_traj)
        self._base = self.next_traj

    def copy(self) -> ExplorationData:
        return ExplorationData(self.batches, self.next_traj)

    def new_source(self) -> None:
        """The next batches come from a new collector (or rollouts): number them after every stored one."""
        self._base = self.next_traj

    def number(self, batch: TensorDictBase) -> TensorDictBase:
        """Renumber ``batch``'s trajectory ids (in place) after every stored one of an earlier source."""
        ids = batch.get(TRAJ_KEY) + self._base
        batch.set(TRAJ_KEY, ids)
        self.next_traj = max(self.next_traj, int(ids.max()) + 1)
        return batch

    def extend(self, batch: TensorDictBase, *, numbered: bool = False) -> None:
        """Store ``batch`` (renumbered first unless ``numbered``: :meth:`number` already ran on it)."""
        self.batches.append(batch if numbered else self.number(batch))

    @property
    def frames(self) -> int:
        return sum(b.numel() for b in self.batches)


def collect(env: EnvBase, policy, frames: int, *, frames_per_batch: int, data: ExplorationData,
            on_batch: Callable[[TensorDictBase], None] | None = None, keep: Sequence | None = None,
            init_random_frames: int = 0, progress=None) -> None:
    """Run a TorchRL ``Collector`` for ``frames`` env steps (``policy=None``: uniform random actions), store
    every batch in ``data`` (only the ``keep`` keys) and call ``on_batch(batch)`` after each."""
    if frames <= 0:
        return
    data.new_source()
    whole = frames // frames_per_batch * frames_per_batch
    # A collector only takes whole batches: the rest of the budget is one shorter batch of a second one.
    for total, per_batch in ((whole, frames_per_batch), (frames - whole, frames - whole)):
        if total == 0:
            continue
        collector = Collector(env, policy, frames_per_batch=per_batch, total_frames=total,
                              init_random_frames=init_random_frames, env_device="cpu", storing_device="cpu",
                              exploration_type=ExplorationType.RANDOM)
        try:
            for batch in collector:
                data.number(batch)  # before on_batch: a latent explorer's world model needs distinct ids
                if on_batch is not None:
                    on_batch(batch)
                    collector.update_policy_weights_()
                data.extend(batch.select(*keep) if keep is not None else batch, numbered=True)
                if progress is not None:
                    progress.update(batch.numel())
        finally:
            collector.shutdown()
        data.new_source()


def rollout_policy(env: EnvBase, policy, steps: int, reset: TensorDictBase | None = None) -> TensorDictBase:
    """``steps`` steps of ``policy`` (``None``: uniform random actions) in ``env`` from a reset; ``reset``: a reset
    tensordict whose ``("intervention", ...)`` entries (if any) reach the factored POMDP under any transforms
    (passed as its ``intervention=`` reset keyword, which ``TransformedEnv`` forwards; inside the tensordict
    ``TransformedEnv`` would drop them)."""
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        if reset is None:
            return env.rollout(steps, policy, break_when_any_done=False)
        intervention = reset.get(keys.INTERVENTION, None)
        start = env.reset(reset) if intervention is None else env.reset(reset.exclude(keys.INTERVENTION),
                                                                          intervention=intervention)
        return env.rollout(steps, policy, tensordict=start, auto_reset=False, break_when_any_done=False)


def _with_traj_ids(rollout: TensorDictBase) -> TensorDictBase:
    rows = torch.arange(rollout.shape[0]).unsqueeze(-1).expand(rollout.shape[:2])
    rollout.set(TRAJ_KEY, rows.clone())
    return rollout


def _store(data: ExplorationData | None, rollout: TensorDictBase, keep: Sequence | None, progress) -> None:
    """Append ``rollout`` to ``data`` (each row one trajectory, numbered after every earlier one) and count its
    steps on ``progress``; either may be ``None``."""
    if data is not None:
        data.new_source()
        rollout = data.number(_with_traj_ids(rollout))  # in place: the caller may train on it next
        data.extend(rollout.select(*keep) if keep is not None else rollout, numbered=True)
    if progress is not None:
        progress.update(rollout.numel())
