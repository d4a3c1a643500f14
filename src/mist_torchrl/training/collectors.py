"""The collector of a DreamerV3 run: one TorchRL ``Collector`` in the learner's process, or worker processes
(TorchRL's ``MultiSyncCollector`` or ``RayCollector``) that each build their own envs from an
:class:`~mist_torchrl.envs.EnvFactory`."""

from __future__ import annotations

import os

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from mist_torchrl.arguments import check_choice
from mist_torchrl.envs.factory import EnvFactory, WorkerEnv

__all__ = ["BACKENDS", "make_collector", "merge_worker_rows", "worker_envs"]

#: Where worker processes run: ``local`` (``MultiSyncCollector``) or ``ray`` (``RayCollector``).
BACKENDS = ("local", "ray")


def worker_envs(factory: EnvFactory, *, num_envs: int, workers: int, seed: int, state_dim: int,
                belief_dim: int) -> list[WorkerEnv]:
    """One :class:`~mist_torchrl.envs.WorkerEnv` per worker; worker ``w`` steps envs ``w * k .. (w + 1) * k - 1`` of
    the single-process run (``k = num_envs / workers``, same seeds)."""
    if workers < 1 or num_envs % workers:
        raise ValueError(f"workers={workers} must be >= 1 and divide num_envs={num_envs}")
    k = num_envs // workers
    return [WorkerEnv(factory, num_envs=k, seed=seed + w * k, state_dim=state_dim, belief_dim=belief_dim)
            for w in range(workers)]


def merge_worker_rows(data):
    """A ``RayCollector`` batch ``[workers, k, time]`` as ``[workers * k, time]`` env rows (what the replay
    storage takes). Each remote collector numbers its trajectories from 0, so worker ``w``'s id ``i``
    becomes ``i * workers + w``: unique across workers, increasing within each."""
    workers = data.shape[0]
    traj = data.get(("collector", "traj_ids"))
    offset = torch.arange(workers, device=traj.device).view(workers, *([1] * (traj.ndim - 1)))
    data.set(("collector", "traj_ids"), traj * workers + offset)
    if any(name is not None for name in data.names):  # the remote batches carry a "time" dim name
        data = data.rename(*([None] * data.batch_dims))
    return data.reshape(-1, *data.shape[2:])


def make_collector(policy, *, device: torch.device, frames_per_batch: int, total_frames: int,
                   init_random_frames: int = 0, env=None, factory: EnvFactory | None = None, num_envs: int = 1,
                   workers: int = 1, backend: str = "local", ray_address: str | None = None, seed: int = 0,
                   state_dim: int | None = None, belief_dim: int | None = None, compile_policy: bool = False):
    """The collector over ``policy``, yielding ``[num_envs, time]`` batches with unique trajectory ids.

    ``workers=1, backend="local"``: one TorchRL ``Collector`` over ``env`` in this process. Otherwise
    ``workers`` processes, each building its own env of ``num_envs / workers`` envs from ``factory``
    (:func:`worker_envs`, seeds from ``seed``, primer of ``state_dim`` / ``belief_dim``; ``env`` unused):
    TorchRL's ``MultiSyncCollector`` (``backend="local"``, batches concatenated along the env dim) or
    ``RayCollector`` (``backend="ray"``; a local Ray cluster is started when ``ray_address`` is ``None``).
    Either syncs ``policy``'s weights (the MIST mask, a registered submodule of the actor, included) to every
    worker before each batch, so each batch is collected with the weights of the updates before it.
    ``compile_policy``: TorchRL compiles the policy at its first call (on Ray, in each remote collector).
    """
    check_choice("backend", backend, BACKENDS)
    common = dict(frames_per_batch=frames_per_batch, total_frames=total_frames, init_random_frames=init_random_frames,
                  exploration_type=ExplorationType.RANDOM)
    compiled = {"compile_policy": True} if compile_policy else {}
    if workers == 1 and backend == "local":
        if env is None:
            raise ValueError("one collector in this process (workers=1, backend='local') needs env")
        return Collector(env, policy, policy_device=device, env_device="cpu", storing_device="cpu", **common,
                         **compiled)
    if factory is None or state_dim is None or belief_dim is None:
        raise ValueError("worker processes build their own envs: give factory, state_dim and belief_dim")
    env_fns = worker_envs(factory, num_envs=num_envs, workers=workers, seed=seed, state_dim=state_dim,
                          belief_dim=belief_dim)
    if backend == "local":
        from torchrl.collectors import MultiSyncCollector

        return MultiSyncCollector(env_fns, policy, policy_device=device, env_device="cpu", storing_device="cpu",
                                  cat_results=0, update_at_each_batch=True, use_buffers=True, **common, **compiled)
    from torchrl.collectors.distributed import RayCollector

    ray_init = {"address": ray_address, "ignore_reinit_error": True}
    if ray_address is None:
        # A local cluster with a CPU slot per worker on any machine. Worker logs stay in Ray's log folder (each
        # remote collector prints its whole policy at start); a worker's error still reaches this process.
        ray_init.update(num_cpus=max(workers, os.cpu_count() or 1), include_dashboard=False, log_to_driver=False)
    collector = RayCollector(env_fns, policy, sync=True, update_after_each_batch=True, postproc=merge_worker_rows,
                             **({"collector_kwargs": compiled} if compiled else {}),
                             ray_init_config=ray_init, remote_configs={"num_cpus": 1, "num_gpus": 0},
                             policy_device="cpu", env_device="cpu", storing_device="cpu", **common)
    collector.update_policy_weights_()  # the first sync (RayWeightSyncScheme connects lazily)
    return collector
