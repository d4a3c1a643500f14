"""Env steps/s of the recipe's collector with 1, 2 and 4 workers, in processes and on Ray.

For each env (``--envs``: the built-in factored POMDP and DMControl cheetah-run states by default; also
``metaworld``, ``robosuite``, ``kitchen`` at their env group's default task) and
each worker count (``--workers``), the collector ``mist_dreamer.py`` builds (``make_collector`` as the recipe
calls it: ``build_collector`` in ``benchmarks/_common.py``) at the recipe's default sizes
(``collector.num_envs=8``, ``frames_per_batch=400``) runs the recipe's DreamerV3 policy (MIST on, random
exploration, CPU) with

* ``local``: one TorchRL ``Collector`` in this process for 1 worker (the recipe's default), a
  ``MultiSyncCollector`` of N processes for N > 1;
* ``ray``: TorchRL's ``RayCollector`` with N remote collectors on a local Ray cluster (started once).

Each worker steps ``num_envs / N`` envs (``--envs-per-worker K``: ``num_envs = K x N`` instead, weak
scaling). ``steps_per_s`` is env steps over the wall time of ``--batches`` batches after one warm-up
batch (worker start-up and the first batch are in ``startup_s``), with no learner updates in between. One JSON object, with ``cpu_count``
(``os.cpu_count()``): with fewer cores than workers the workers share them.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/collector_scaling.py [--envs factored,dmc]
        [--workers 1,2,4] [--backends local,ray] [--batches 10] [--envs-per-worker K] [overrides ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch
from _common import DREAMER_PRESETS, build_agent, build_collector, build_env, settings

ROOT = Path(__file__).resolve().parents[1]

# Each suite at its env group's default task (recipes/config/env/*.yaml, _common.ENV_GROUPS), states; the rest at
# mist_dreamer.py's defaults (preset=default: _common.DREAMER).
ENVS = {"factored": ["env=factored"], "dmc": ["env=dmc", "env.task=cheetah-run"], "metaworld": ["env=metaworld"],
        "robosuite": ["env=robosuite"], "kitchen": ["env=kitchen"]}


def check(cfg) -> None:
    """What ``mist_dreamer.py``'s config checks refuse of the collector settings measured here (one line)."""
    c = cfg.collector
    if c.frames_per_batch % c.num_envs:
        raise SystemExit(f"collector.frames_per_batch={c.frames_per_batch} must be a multiple of collector.num_envs="
                         f"{c.num_envs}")
    if c.num_envs % c.workers:
        raise SystemExit(f"collector.workers={c.workers} must divide collector.num_envs={c.num_envs}")
    if (c.workers > 1 or c.backend == "ray") and cfg.env.get("parallel", False):
        raise SystemExit("env.parallel=true with collector.workers > 1 or collector.backend=ray: the workers "
                         "already run in processes of their own; use one or the other")


def measure(cfg, batches: int) -> dict:
    device = torch.device("cpu")
    torch.manual_seed(0)
    probe = build_env(cfg, num_envs=1, seed=cfg.seed)
    parts = build_agent(cfg, probe, device)
    probe.close()
    local = cfg.collector.workers == 1 and cfg.collector.backend == "local"
    env = build_env(cfg, num_envs=cfg.collector.num_envs, seed=cfg.seed, parts=parts) if local else None
    start = time.perf_counter()
    collector = build_collector(cfg, env, parts, device)
    frames, shape = 0, None
    try:
        it = iter(collector)
        shape = list(next(it).shape)  # start-up and the first batch
        startup = time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(batches):
            frames += next(it).numel()
        elapsed = time.perf_counter() - start
    finally:
        collector.shutdown()
        if env is not None and not env.is_closed:  # the collector may have closed it
            env.close()
    return {"steps_per_s": round(frames / elapsed, 1), "frames": frames, "seconds": round(elapsed, 3),
            "startup_s": round(startup, 2), "batch_shape": shape}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", default="factored,dmc")
    parser.add_argument("--workers", default="1,2,4")
    parser.add_argument("--backends", default="local,ray")
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--envs-per-worker", type=int, default=None,
                        help="weak scaling: collector.num_envs = this x workers (50 steps per env per batch) "
                             "instead of the recipe's fixed num_envs split across the workers")
    parser.add_argument("overrides", nargs="*", help="recipe overrides, e.g. collector.num_envs=16")
    args = parser.parse_args()
    try:  # a bad key or value fails here, before any measurement
        settings(args.overrides, presets=DREAMER_PRESETS)
    except ValueError as err:
        parser.error(str(err))
    backends = args.backends.split(",")
    if "ray" in backends:
        import ray

        # One local cluster for every Ray measurement, with a CPU slot per worker even on a small machine.
        ray.init(num_cpus=max(max(int(w) for w in args.workers.split(",")), os.cpu_count() or 1),
                 include_dashboard=False, log_to_driver=False)
    rows = []
    for name in args.envs.split(","):
        for backend in backends:
            for workers in (int(w) for w in args.workers.split(",")):
                sizes = []
                if args.envs_per_worker:
                    n = args.envs_per_worker * workers
                    sizes = [f"collector.num_envs={n}", f"collector.frames_per_batch={50 * n}"]
                cfg = settings([*ENVS[name], *args.overrides, *sizes, f"collector.workers={workers}",
                                f"collector.backend={backend}", "collector.init_random_frames=0"],
                               presets=DREAMER_PRESETS)
                check(cfg)
                row = {"env": name, "task": cfg.env.task, "backend": backend, "workers": workers,
                       "num_envs": cfg.collector.num_envs, "frames_per_batch": cfg.collector.frames_per_batch,
                       **measure(cfg, args.batches)}
                print(json.dumps(row), file=sys.stderr, flush=True)
                rows.append(row)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                            check=False)
    by_key = {(r["env"], r["backend"], r["workers"]): r["steps_per_s"] for r in rows}
    speedup = {f"{env}/{backend}/{workers}": round(rate / by_key[(env, backend, 1)], 3)
               for (env, backend, workers), rate in by_key.items() if (env, backend, 1) in by_key}
    print(json.dumps({"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                      "commit": commit.stdout.strip() or None, "batches": args.batches, "results": rows,
                      "speedup_vs_1_worker": speedup}, indent=1))


if __name__ == "__main__":
    main()
