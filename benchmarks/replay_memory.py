"""Bytes per stored step of the recipe's replay buffer on a pixel run: frames stored twice (``pixels`` and
``("next", "pixels")``) against once (``replay_buffer.pixels_once=true``, :class:`SharedFrames`).

Prints one JSON object. Both buffers are memmap buffers (``replay_buffer.memmap=true``), so the bytes are
those of the files TorchRL's ``LazyMemmapStorage`` and the frame ring allocate, counted on disk after
the buffers are filled with the same collector batches (the recipe's stored keys, random actions):

* ``bytes_per_step``: allocated bytes / buffer capacity (``replay_buffer.size``), what a full buffer costs;
* ``pixel_bytes_per_step``: of which pixel frames; ``frame_bytes``: one frame (uint8 ``[3, H, W]``);
* ``samples_equal``: a sampled batch of the two buffers (same sampler seed) is the same.

    MUJOCO_GL=egl python benchmarks/replay_memory.py [--task pixels] [--size 20000] [--frames 6000]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch


def _bytes(folder: Path, pattern: str = "*") -> int:
    return sum(p.stat().st_size for p in folder.rglob(pattern) if p.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pixels", help="factored task with pixel observations")
    parser.add_argument("--size", type=int, default=20_000, help="replay_buffer.size")
    parser.add_argument("--frames", type=int, default=6_000, help="env steps stored")
    args = parser.parse_args()
    from _common import build_agent, build_env, build_replay_buffer, settings
    from torchrl.collectors import Collector

    from mist_torchrl import keys
    from mist_torchrl.training.replay import replay_keys

    # mist_dreamer.py's defaults (preset=default, env=factored: benchmarks/_common.py), memmap buffers
    cfg = settings([f"env.task={args.task}", f"replay_buffer.size={args.size}", "replay_buffer.memmap=true"])
    parts = build_agent(cfg, build_env(cfg, num_envs=1, seed=0), torch.device("cpu"))
    env = build_env(cfg, num_envs=cfg.collector.num_envs, seed=0, parts=parts)
    info = env.suite_info
    stored = replay_keys(parts.loss)
    report = {"benchmark": "replay_memory", "task": f"{info.suite}/{info.task}", "obs_key": info.obs_key,
              "size": args.size, "num_envs": cfg.collector.num_envs, "stored_frames": args.frames,
              "stored_keys": [k if isinstance(k, str) else "/".join(k) for k in stored], "buffers": {}}
    with tempfile.TemporaryDirectory() as tmp:
        buffers = {}
        for name, once in (("twice", False), ("once", True)):  # the recipe's files: <run dir>/replay_memmap
            folder = Path(tmp) / name / "replay_memmap"
            buffers[name] = (build_replay_buffer(cfg, obs_key=info.obs_key, episode_length=info.episode_length,
                                                 memmap_dir=folder, pixels_once=once), folder)
        collector = Collector(env, None, frames_per_batch=cfg.collector.frames_per_batch, total_frames=args.frames)
        for data in collector:
            data = data.select(*stored)
            for rb, _ in buffers.values():
                rb.extend(data)
        collector.shutdown()
        frame = data[keys.PIXELS]
        frame_bytes = frame[0, 0].numel() * frame.element_size()
        samples = []
        for name, (rb, folder) in buffers.items():
            torch.manual_seed(0)
            samples.append(rb.sample())
            total = _bytes(folder)
            pixels = _bytes(folder / "frames") if name == "once" else _bytes(folder / "storage", "pixels.memmap")
            report["buffers"][name] = {"bytes_per_step": round(total / args.size, 1),
                                       "pixel_bytes_per_step": round(pixels / args.size, 1),
                                       "allocated_bytes": total}
        report["frame_bytes"] = frame_bytes
        a, b = samples
        report["samples_equal"] = set(a.keys(True, True)) == set(b.keys(True, True)) and all(
            torch.equal(a[k], b[k]) for k in a.keys(True, True))
    twice, once = report["buffers"]["twice"]["bytes_per_step"], report["buffers"]["once"]["bytes_per_step"]
    report["ratio_once_to_twice"] = round(once / twice, 3)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
