"""What a ``TensorDictModule`` costs per output tensor, beyond the module it wraps.

A module returning ``N`` tensors (``x + i``, ``i < N``, on a small ``[8, 4]`` input) is called plainly and through
``TensorDictModule(module, in_keys=["x"], out_keys=[f"y{i}" ...])``; ``overhead_us[N]`` is the median time of the
wrapped call minus the plain call, and ``per_output_us`` the least-squares slope of that overhead over ``N``.
tensordict writes each output through ``TensorDict.from_any``, which in tensordict 0.14 asks
``importlib.util.find_spec("pandas")`` once per tensor (to test for a ``DataFrame``), a search of ``sys.path``
when pandas is not installed: ``from_any_us`` and ``find_spec_pandas_us`` time those two calls alone.
Prints one JSON line, with the versions, whether pandas is installed and the length of ``sys.path``.

    python benchmarks/tensordict_outputs.py [--outputs 1,2,4,8] [--calls 300] [--repeats 5]
"""

import argparse
import importlib.util
import json
import statistics
import sys
import time

import tensordict
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn


class Outputs(nn.Module):
    """``N`` small outputs from one input."""

    def __init__(self, n: int):
        super().__init__()
        self.n = n

    def forward(self, x):
        out = tuple(x + i for i in range(self.n))
        return out if self.n > 1 else out[0]


def per_call_us(fn, calls: int, repeats: int) -> float:
    """Median over ``repeats`` of the mean time of ``calls`` calls of ``fn``, in microseconds."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(times)


def slope(xs, ys) -> float:
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outputs", default="1,2,4,8", help="comma-separated output counts N")
    parser.add_argument("--calls", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    counts = [int(n) for n in args.outputs.split(",")]
    if not counts or min(counts) < 1 or len(set(counts)) < 2:
        parser.error(f"--outputs needs at least two distinct positive counts, got {args.outputs!r}")
    x = torch.randn(8, 4)
    td = TensorDict({"x": x}, [8])
    plain_us, wrapped_us, overhead_us = {}, {}, {}
    with torch.no_grad():
        for n in counts:
            module = Outputs(n)
            wrapped = TensorDictModule(module, in_keys=["x"], out_keys=[f"y{i}" for i in range(n)])
            plain_us[n] = per_call_us(lambda m=module: m(x), args.calls, args.repeats)
            wrapped_us[n] = per_call_us(lambda w=wrapped: w(td), args.calls, args.repeats)
            overhead_us[n] = wrapped_us[n] - plain_us[n]
    print(json.dumps({
        "benchmark": "tensordict_outputs", "tensordict": tensordict.__version__, "torch": torch.__version__,
        "pandas_installed": importlib.util.find_spec("pandas") is not None, "sys_path_entries": len(sys.path),
        "calls": args.calls, "repeats": args.repeats,
        "plain_us": {n: round(v, 2) for n, v in plain_us.items()},
        "wrapped_us": {n: round(v, 2) for n, v in wrapped_us.items()},
        "overhead_us": {n: round(v, 2) for n, v in overhead_us.items()},
        "per_output_us": round(slope(counts, [overhead_us[n] for n in counts]), 2),
        "from_any_us": round(per_call_us(lambda: TensorDict.from_any(x), args.calls * 5, args.repeats), 3),
        "find_spec_pandas_us": round(per_call_us(lambda: importlib.util.find_spec("pandas"), args.calls * 5,
                                                 args.repeats), 3),
        "torch_threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
