"""MINE on correlated Gaussians, where the true MI is -d/2 log(1 - rho^2).

For each (d, rho): train the EMA bias-corrected MINE (2x256 ELU statistics
network, Adam) on fresh batches, then evaluate the DV bound on fresh samples.
Prints one JSON line per case and a summary line.

    python benchmarks/mine_gaussians.py                          # the five standard cases
    python benchmarks/mine_gaussians.py --cases 10,0.9 --batch 16384 --shuffles 4
"""

import argparse
import json
import math
import time

import torch

from mist_torchrl.structure.mine import MINE, gaussian_mi

STANDARD = "1,0.5 1,0.9 5,0.5 5,0.9 10,0.5"


def sample(n: int, d: int, rho: float, generator: torch.Generator):
    x = torch.randn(n, d, generator=generator)
    y = rho * x + math.sqrt(1 - rho**2) * torch.randn(n, d, generator=generator)
    return x, y


def run_case(d: int, rho: float, *, batch: int, steps: int, lr: float, shuffles: int, eval_samples: int, seed: int):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    mine = MINE(d, d, num_shuffles=shuffles)
    opt = torch.optim.Adam(mine.parameters(), lr=lr)
    start = time.perf_counter()
    for _ in range(steps):
        x, y = sample(batch, d, rho, g)
        surrogate, _ = mine(x, y)
        opt.zero_grad()
        (-surrogate).backward()
        opt.step()
    x, y = sample(eval_samples, d, rho, g)
    estimate = mine.estimate(x, y)
    truth = gaussian_mi(d, rho)
    return {
        "d": d, "rho": rho, "true_mi": round(truth, 4), "estimate": round(estimate, 4),
        "rel_error": round((estimate - truth) / truth, 4), "batch": batch, "steps": steps, "shuffles": shuffles,
        "lr": lr, "seed": seed, "train_s": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=STANDARD.split(), help="d,rho pairs")
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--shuffles", type=int, default=1)
    parser.add_argument("--eval-samples", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    results = []
    for case in args.cases:
        d, rho = case.split(",")
        result = run_case(int(d), float(rho), batch=args.batch, steps=args.steps, lr=args.lr, shuffles=args.shuffles,
                          eval_samples=args.eval_samples, seed=args.seed)
        results.append(result)
        print(json.dumps(result), flush=True)
    print(json.dumps({"benchmark": "mine_gaussians", "max_abs_rel_error": max(abs(r["rel_error"]) for r in results)}))


if __name__ == "__main__":
    main()
