"""Raw batched step throughput of the built-in factored POMDP.

Prints one JSON line: ``{"steps_per_s": ..., "num_envs": ..., ...}``, the median
over repeats of ``num_envs * steps / seconds`` for ``env.step`` driven through
TorchRL's public API (no policy, actions drawn once).

    python benchmarks/env_throughput.py [--num-envs 4096] [--steps 200] [--repeats 5] [--spec default]
"""

import argparse
import json
import statistics
import time

import torch

from mist_torchrl.envs import FactoredPOMDPEnv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--spec", default="default")
    args = parser.parse_args()
    env = FactoredPOMDPEnv(args.spec, num_envs=args.num_envs)
    td = env.reset()
    td["action"] = env.action_spec.rand()
    rates = []
    with torch.no_grad():
        for _ in range(args.repeats + 1):  # first pass warms up
            start = time.perf_counter()
            for _ in range(args.steps):
                out = env.step(td)
            rates.append(args.num_envs * args.steps / (time.perf_counter() - start))
    rates = rates[1:]
    assert torch.isfinite(out["next", "reward"]).all()
    print(
        json.dumps(
            {
                "benchmark": "env_throughput",
                "spec": args.spec,
                "num_envs": args.num_envs,
                "steps": args.steps,
                "repeats": args.repeats,
                "torch_threads": torch.get_num_threads(),
                "steps_per_s": round(statistics.median(rates)),
                "steps_per_s_min": round(min(rates)),
                "steps_per_s_max": round(max(rates)),
            }
        )
    )


if __name__ == "__main__":
    main()
