"""Does ``optim.compile`` pay? Compile time, compiled and eager update time, and the break-even update count.

Builds the recipe's learner step twice from the same seed at the same sizes (the recipe's default preset
unless overridden): once eager, once compiled as ``mist_dreamer.py`` compiles it with ``optim.compile=<mode>``
(``--mode``): ``true``, the whole step (``CheckedOptimizationStepper(compile_train_step=True)`` after
``compile_workarounds``); ``networks`` / ``world_model`` / ``losses``, parts of the learner on their own and the
step eager (``compile_networks``). ``compile_s`` is the wall time of the compiled stepper's ``warmup`` (``true`` only:
where torch.compile traces and builds its kernels) plus its first update (where the networks compile),
plus what its 3 warm-up updates take over the compiled median (a graph compiled again there);
the two steppers are then stepped interleaved on the same sample, ``--repeats``
each after those 3 warm-up updates. Prints one JSON line with the medians ``eager_s`` and ``compiled_s``, their
ratio, ``break_even_updates = (compile_s - compiled_s) / (eager_s - compiled_s)`` (the first update's own cost
left out of the compile time; null when compiling does not make an update faster), the update count of a run of the preset's length (``run_updates``, as the recipe's
schedule gives it) and ``net_s``, what compiling saves on such a run (negative: it costs), with the sizes.

    python benchmarks/compile_cost.py [--repeats 20] [--mode true|networks|world_model|losses] [overrides ...]
    python benchmarks/compile_cost.py replay_buffer.seq_len=64 networks.hidden_dim=128 networks.rnn_hidden_dim=128 \
        networks.obs_embed_dim=128 networks.num_categoricals=16      # a larger model
"""

import argparse
import json
import statistics
import time

import torch
from _common import DREAMER_PRESETS, build_agent, build_env, build_optimizer, settings, warmup_frames
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3UpdateRatio

from mist_torchrl.training import REGIONAL_COMPILE, CheckedOptimizationStepper, compile_regions, compile_workarounds

MODES = ("true", *REGIONAL_COMPILE)


def make(cfg, env, batch, mode=None):
    """The recipe's stepper, eager (``mode=None``) or compiled as ``optim.compile=<mode>`` compiles it."""
    torch.manual_seed(0)
    parts = build_agent(cfg, env, torch.device("cpu"))
    stepper = CheckedOptimizationStepper(parts.loss, build_optimizer(cfg, parts), parts.target_updater,
                                         compile_train_step=mode == "true", cudagraph=False)
    compile_regions(mode, parts.loss)
    parts.loss.structure_loss.set_progress(0.5)  # every structure term active
    sample = batch.clone()
    sample.update(parts.sample_template(*batch.shape))
    return stepper, sample


def run_updates(cfg) -> int:
    """The learner updates of a plain ``mist_dreamer.py`` run of ``cfg``'s length: the recipe's schedule
    (TorchRL's ``DreamerV3UpdateRatio`` at ``optim.train_ratio``) called after every collector batch from the
    warm-up frames on."""
    B, T, c = cfg.replay_buffer.batch_size, cfg.replay_buffer.seq_len, cfg.collector
    schedule = DreamerV3UpdateRatio(cfg.optim.train_ratio / (B * T))
    frames = range(c.frames_per_batch, c.total_frames + 1, c.frames_per_batch)
    return sum(schedule(f) for f in frames if f >= warmup_frames(cfg))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--mode", default="true", choices=MODES, help="optim.compile's value (default: true)")
    parser.add_argument("overrides", nargs="*", help="recipe overrides, e.g. networks.hidden_dim=128")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    try:  # mist_dreamer.py's defaults (preset=default, env=factored: benchmarks/_common.py) with the overrides
        cfg = settings([*args.overrides, "optim.compile=false"], presets=DREAMER_PRESETS)
    except ValueError as err:
        parser.error(str(err))
    B, T = cfg.replay_buffer.batch_size, cfg.replay_buffer.seq_len
    env = build_env(cfg, num_envs=B, seed=0)
    batch = env.rollout(T)
    env.close()
    compile_workarounds()
    eager = make(cfg, env, batch)
    compiled = make(cfg, env, batch, args.mode)
    start = time.perf_counter()
    if args.mode == "true":  # the recipe warms the compiled step up; the networks compile in their first update
        compiled[0].warmup(compiled[1].clone())
    compiled[0].step(None, compiled[1].clone())
    compile_s = time.perf_counter() - start
    times = {"eager": [], "compiled": []}
    warm_up = []  # the compiled stepper's 3 warm-up updates: a graph compiled again there is compile time too
    for i in range(args.repeats + 3):
        for name, (stepper, sample) in (("eager", eager), ("compiled", compiled)):
            start = time.perf_counter()
            stepper.step(None, sample.clone())
            elapsed = time.perf_counter() - start
            if i >= 3:
                times[name].append(elapsed)
            elif name == "compiled":
                warm_up.append(elapsed)
    eager_s, compiled_s = (statistics.median(times[k]) for k in ("eager", "compiled"))
    compile_s += sum(max(t - compiled_s, 0.0) for t in warm_up)
    compile_overhead = compile_s - compiled_s  # the first update would have cost compiled_s anyway
    saving = eager_s - compiled_s
    updates = run_updates(cfg)
    n = cfg.networks
    print(json.dumps({
        "benchmark": "compile_cost", "batch": B, "seq_len": T, "imagination_horizon": cfg.loss.imagination_horizon,
        "hidden_dim": n.hidden_dim, "rnn_hidden_dim": n.rnn_hidden_dim,
        "state_dim": n.num_categoricals * n.num_classes, "mist_enabled": cfg.mist.enabled,
        "params": sum(p.numel() for p in eager[0].loss_module.parameters()), "mode": args.mode, "repeats": args.repeats,
        "compile_s": round(compile_s, 1), "eager_s": round(eager_s, 4), "compiled_s": round(compiled_s, 4),
        "ratio": round(compiled_s / eager_s, 3),
        "break_even_updates": round(compile_overhead / saving) if saving > 0 else None,
        "run_updates": updates, "net_s": round(updates * saving - compile_overhead, 1),
        "torch_threads": torch.get_num_threads(), "torch": torch.__version__}))


if __name__ == "__main__":
    main()
