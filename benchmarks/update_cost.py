"""Cost of one full training update with the MIST terms against the same update without them.

Same sizes (the recipe's default preset unless overridden), one process, the three
variants interleaved, each with the recipe's optimizer param groups (``build_optimizer``);
prints one JSON line with the medians ``mist_s`` (the recipe's MIST-WM default,
``mist.enabled=true`` with whatever overrides are given, stepped by the recipe's optimizer
choice ``optim.foreach``), ``baseline_s`` (plain DreamerV3, ``mist.enabled=false``, same
optimizer choice), ``torchrl_s`` (the MIST update stepped by TorchRL's stock
``DreamerV3Optimizer``), the ratios ``ratio = mist_s / baseline_s`` and
``ratio_vs_torchrl = mist_s / torchrl_s``, the medians of the ``optimizer.step()`` part of
the ``mist`` and ``torchrl`` updates (``mist_optimizer_ms``, ``torchrl_optimizer_ms``: the
whole update hides a difference of this size under its run-to-run noise), and the sizes
measured (batch, sequence length, latent and network sizes, parameter counts). Eager, no
compile, unless ``optim.compile=networks``, ``world_model`` or ``losses`` is given: then ``mist_s`` and
``baseline_s`` are updates with their networks (and losses) compiled as the recipe compiles them
(``compile_networks``; they compile in the warm-up updates) and ``torchrl_s`` stays the eager
update with TorchRL's optimizer. ``optim.compile=true`` (the whole step) is measured by
``benchmarks/compile_cost.py``.

    python benchmarks/update_cost.py [--repeats 30] [overrides ...]
    python benchmarks/update_cost.py replay_buffer.batch_size=32 mist.gate=coordinate
    python benchmarks/update_cost.py optim.foreach=false   # mist_s: TorchRL's optimizer too
    python benchmarks/update_cost.py optim.compile=networks   # mist_s, baseline_s: compiled networks
    python benchmarks/update_cost.py --no-baseline optim.compile=losses   # mist_s against torchrl_s only
"""

import argparse
import json
import statistics
import time

import torch
from _common import DREAMER_PRESETS, build_agent, build_env, build_optimizer, settings
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3OptimizationStepper, DreamerV3Optimizer

from mist_torchrl.training import REGIONAL_COMPILE, compile_regions


def make(cfg, env, batch, optimizer_class=None, step_times=None, compiled=True):
    """The recipe's stepper for ``cfg`` and a sample; ``compiled=False`` ignores ``optim.compile``."""
    torch.manual_seed(0)
    parts = build_agent(cfg, env, torch.device("cpu"))
    if compiled:
        compile_regions(cfg.optim.compile, parts.loss)
    optimizer = build_optimizer(cfg, parts, optimizer_class)  # None: the recipe's choice (optim.foreach)
    if step_times is not None:  # the duration of each optimizer.step()
        started = []
        optimizer.register_step_pre_hook(lambda *_: started.append(time.perf_counter()))
        optimizer.register_step_post_hook(lambda *_: step_times.append(time.perf_counter() - started.pop()))
    stepper = DreamerV3OptimizationStepper(parts.loss, optimizer, parts.target_updater, compile_train_step=False,
                                           cudagraph=False)
    sample = batch.clone()
    sample.update(parts.sample_template(*batch.shape))
    return stepper, sample


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the plain DreamerV3 update (baseline_s and ratio are null): with optim.compile, "
                             "one learner less to compile")
    parser.add_argument("overrides", nargs="*", help="recipe overrides, e.g. networks.hidden_dim=128")
    args = parser.parse_args()
    try:  # mist_dreamer.py's defaults (preset=default, env=factored: benchmarks/_common.py) with the overrides
        base = settings([*args.overrides, "mist.enabled=false"], presets=DREAMER_PRESETS)
        mist = settings([*args.overrides, "mist.enabled=true"], presets=DREAMER_PRESETS)
    except ValueError as err:
        parser.error(str(err))
    if mist.optim.compile is True:
        parser.error("optim.compile=true (the whole learner step) is measured by benchmarks/compile_cost.py; "
                     f"valid here: false, {', '.join(REGIONAL_COMPILE)}")
    B, T = base.replay_buffer.batch_size, base.replay_buffer.seq_len
    env = build_env(base, num_envs=B, seed=0)
    batch = env.rollout(T)
    optimizer_times = {"mist": [], "torchrl": []}
    steppers = {} if args.no_baseline else {"baseline": make(base, env, batch)}
    steppers.update(mist=make(mist, env, batch, None, optimizer_times["mist"]),
                    torchrl=make(mist, env, batch, DreamerV3Optimizer, optimizer_times["torchrl"], compiled=False))
    for name in ("mist", "torchrl"):
        steppers[name][0].loss_module.structure_loss.set_progress(0.5)  # every term active
    times = {name: [] for name in steppers}
    for i in range(args.repeats + 3):
        for name, (stepper, sample) in steppers.items():
            start = time.perf_counter()
            stepper.step(None, sample.clone())
            if i >= 3:  # warm-up
                times[name].append(time.perf_counter() - start)
    mist_s, torchrl_s = (statistics.median(times[k]) for k in ("mist", "torchrl"))
    baseline_s = None if args.no_baseline else statistics.median(times["baseline"])
    optimizer_ms = {k: round(statistics.median(v[3:]) * 1e3, 2) for k, v in optimizer_times.items()}
    n = mist.networks
    sizes = {"batch": B, "seq_len": T, "imagination_horizon": mist.loss.imagination_horizon,
             "hidden_dim": n.hidden_dim, "rnn_hidden_dim": n.rnn_hidden_dim,
             "state_dim": n.num_categoricals * n.num_classes, "num_blocks": n.num_blocks,
             "mist_gate": mist.mist.gate,
             "params_mist": sum(p.numel() for p in steppers["mist"][0].loss_module.parameters()),
             "params_baseline": None if args.no_baseline else
             sum(p.numel() for p in steppers["baseline"][0].loss_module.parameters())}
    print(json.dumps({"benchmark": "update_cost", **sizes, "repeats": args.repeats,
                      "mist_s": round(mist_s, 4), "baseline_s": None if baseline_s is None else round(baseline_s, 4),
                      "ratio": None if baseline_s is None else round(mist_s / baseline_s, 3),
                      "torchrl_s": round(torchrl_s, 4),
                      "ratio_vs_torchrl": round(mist_s / torchrl_s, 3), "optim_foreach": mist.optim.foreach,
                      "optim_compile": mist.optim.compile,
                      "mist_optimizer_ms": optimizer_ms["mist"], "torchrl_optimizer_ms": optimizer_ms["torchrl"],
                      "torch_threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
