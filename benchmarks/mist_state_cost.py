"""Cost of the MIST-state transform in a TorchRL collector: env steps/s with and without it.

Prints one JSON line with the median env steps/s of a ``Collector`` over the same batched env
with a random policy, without the transform (``plain_steps_per_s``), with ``MistStateTransform``
in ``features="mist"`` mode (``mist_steps_per_s``) and their ratio, the three interleaved in one
process (so machine load hits them alike). The world model has the default recipe's sizes
(``recipes/config``, ``--preset``'s values, copied in ``benchmarks/_common.py``), untrained: the cost does not
depend on the weights.

    python benchmarks/mist_state_cost.py [--num-envs 8] [--frames 4000] [--repeats 5] [--preset default]
"""

import argparse
import json
import statistics
import time

import torch
from _common import DREAMER_PRESETS, build_agent, build_env, settings
from torchrl.collectors import Collector

from mist_torchrl.policies.mist_state import MistStateTransform


def rate(env, frames: int, per_batch: int) -> float:
    collector = Collector(env, None, frames_per_batch=per_batch, total_frames=frames)
    start = time.perf_counter()
    n = sum(batch.numel() for batch in collector)
    seconds = time.perf_counter() - start
    collector.shutdown()
    return n / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--preset", default="default", choices=tuple(DREAMER_PRESETS),
                        help="mist_dreamer.py's preset (recipes/config/preset) of the world model's sizes")
    parser.add_argument("--task", default="default", help="factored task")
    args = parser.parse_args()
    cfg = settings([f"preset={args.preset}", f"env.task={args.task}"], presets=DREAMER_PRESETS)
    torch.manual_seed(0)
    parts = build_agent(cfg, build_env(cfg, num_envs=1, seed=0), torch.device("cpu"))
    plain = build_env(cfg, num_envs=args.num_envs, seed=0)
    mist = build_env(cfg, num_envs=args.num_envs, seed=0)
    mist.append_transform(MistStateTransform(parts))
    per_batch = args.num_envs * 50
    rate(plain, per_batch, per_batch), rate(mist, per_batch, per_batch)  # warm-up
    plain_rates, mist_rates = [], []
    for _ in range(args.repeats):
        plain_rates.append(rate(plain, args.frames, per_batch))
        mist_rates.append(rate(mist, args.frames, per_batch))
    p, m = statistics.median(plain_rates), statistics.median(mist_rates)
    print(json.dumps({
        "plain_steps_per_s": round(p, 1), "mist_steps_per_s": round(m, 1), "ratio": round(m / p, 3),
        "num_envs": args.num_envs, "frames": args.frames, "repeats": args.repeats, "preset": args.preset,
        "task": args.task, "latent_dims": parts.state_dim + parts.belief_dim, "torch_threads": torch.get_num_threads(),
    }))


if __name__ == "__main__":
    main()
