"""Cost of Curious Replay's prioritised sequence buffer: one ``sample`` and one ``update_priority`` per update.

The buffer of :func:`mist_torchrl.exploration.prioritized_sequence_replay_buffer` at the probing table's sizes
(``size=100000``, ``batch_size=16``, ``seq_len=16``, filled with ``--frames`` steps as ``[num_envs, time]``
collector batches), then ``--updates`` rounds of ``sample(return_info=True)`` and ``update_priority`` of the sampled
start points (random priorities), as ``CuriousReplayAdapter`` does per world-model update. Prints one JSON line
with the median ``sample_ms`` and ``update_ms`` and which segment trees the sampler holds (``tree``: TorchRL's
compiled ``SumSegmentTreeFp32``, or whatever else a given install puts there).

    python benchmarks/prioritized_replay.py [--frames 32000] [--num-envs 8] [--updates 200]
"""

import argparse
import json
import statistics
import time

import torch
import torchrl
from tensordict import TensorDict

from mist_torchrl.exploration import prioritized_sequence_replay_buffer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=100_000)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--seq-len", type=int, default=16)
    parser.add_argument("--frames", type=int, default=32_000)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--frames-per-batch", type=int, default=400)
    parser.add_argument("--updates", type=int, default=200)
    args = parser.parse_args()
    if args.frames > args.size or args.frames_per_batch % args.num_envs:
        parser.error("need --frames <= --size and --num-envs dividing --frames-per-batch")
    torch.manual_seed(0)
    rb = prioritized_sequence_replay_buffer(size=args.size, batch_size=args.batch_size, seq_len=args.seq_len)
    steps, traj_key = args.frames_per_batch // args.num_envs, rb.sampler.traj_key
    for b in range(args.frames // args.frames_per_batch):
        traj = (b * args.num_envs + torch.arange(args.num_envs))[:, None].expand(args.num_envs, steps).clone()
        rb.extend(TensorDict({traj_key: traj, "obs": torch.randn(args.num_envs, steps, 8)}, [args.num_envs, steps]))
    sample_ms, update_ms = [], []
    for i in range(args.updates + 5):
        start = time.perf_counter()
        _, info = rb.sample(return_info=True)
        mid = time.perf_counter()
        index = info["index"]
        index = torch.stack([torch.as_tensor(j) for j in index], -1) if isinstance(index, tuple) else index
        starts = index.reshape(args.batch_size, args.seq_len, -1)[:, 0]
        rb.update_priority(starts, torch.rand(args.batch_size) * 10)
        end = time.perf_counter()
        if i >= 5:  # warm-up
            sample_ms.append((mid - start) * 1e3)
            update_ms.append((end - mid) * 1e3)
    print(json.dumps({"benchmark": "prioritized_replay", "torch": torch.__version__, "torchrl": torchrl.__version__,
                      "tree": type(rb.sampler._sum_tree).__name__, "size": args.size, "stored": len(rb),
                      "batch_size": args.batch_size, "seq_len": args.seq_len, "updates": args.updates,
                      "sample_ms": round(statistics.median(sample_ms), 3),
                      "update_ms": round(statistics.median(update_ms), 3),
                      "torch_threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
