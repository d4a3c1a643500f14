"""Cost of the task sequence's curriculum as the recipe runs it (issue 30): scoring at each task boundary.

With ``sequence.curriculum=disagreement`` the recipe does nothing per collector batch; at each task boundary it
fits an ensemble of ``sequence.members`` one-step latent predictors on 16 replayed batches of the last task
(``sequence.ensemble_updates`` Adam steps) and scores each task left on ``sequence.score_steps`` random-policy
steps of its env (:func:`~mist_torchrl.curriculum.score_candidates`; the env rollouts are left out here, they are
collection, not learning). The reference is one learner update of the recipe's default agent (world model + actor
+ value + MIST terms, the recipe's optimizer, TorchRL's ``DreamerV3OptimizationStepper``, eager).

Prints one JSON line: the medians ``wm_update_s`` and ``boundary_s`` (fit plus scoring of ``--candidates``),
``updates_per_task`` (the learner updates one task gets at ``collector.total_frames`` and ``optim.train_ratio``),
``boundary_ratio = boundary_s / wm_update_s`` (the boundary in world-model updates) and ``overhead_ratio =
boundary_ratio / updates_per_task`` (the boundary's cost spread over the task's updates: the per-update figure
issue 30's target of <= 0.1 is about).

    python benchmarks/sequence_boundary_cost.py [--repeats 5] [--candidates 2] [overrides ...]
    python benchmarks/sequence_boundary_cost.py collector.total_frames=10000   # preset=sequence's budget per task
"""

import argparse
import json
import statistics
import time

import torch
from _common import DREAMER_PRESETS, build_agent, build_env, build_optimizer, settings
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3OptimizationStepper

from mist_torchrl.curriculum import score_candidates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--candidates", type=int, default=2, help="tasks left to score at the boundary")
    parser.add_argument("--members", type=int, default=5, help="sequence.members")
    parser.add_argument("--ensemble-updates", type=int, default=200, help="sequence.ensemble_updates")
    parser.add_argument("--score-steps", type=int, default=64, help="sequence.score_steps")
    parser.add_argument("overrides", nargs="*", help="recipe overrides, e.g. preset=debug")
    args = parser.parse_args()
    cfg = settings(args.overrides, presets=DREAMER_PRESETS)
    torch.set_num_threads(1)
    B, T, N = cfg.replay_buffer.batch_size, cfg.replay_buffer.seq_len, cfg.collector.num_envs
    torch.manual_seed(0)
    env = build_env(cfg, num_envs=max(B, N), seed=0)
    parts = build_agent(cfg, env, torch.device("cpu"))
    stepper = DreamerV3OptimizationStepper(parts.loss, build_optimizer(cfg, parts), parts.target_updater,
                                           compile_train_step=False, cudagraph=False)
    structure_loss = getattr(parts.loss, "structure_loss", None)
    if structure_loss is not None:
        structure_loss.set_progress(0.5)
    keep = [k for k in env.rollout(2).keys(True, True) if not (isinstance(k, tuple) and k[0] == "collector")]
    sample = env.rollout(T)[:B]
    fit = [env.rollout(T)[:B].select(*keep, strict=False) for _ in range(16)]
    candidates = [env.rollout(args.score_steps)[:N].select(*keep, strict=False) for _ in range(args.candidates)]

    def wm_update():
        batch = sample.clone()
        batch.update(parts.sample_template(B, T))
        stepper.step(None, batch)

    def boundary():
        score_candidates(parts, fit, candidates, members=args.members, updates=args.ensemble_updates, seed=0)

    wm, bd = [], []
    for i in range(args.repeats + 1):
        t = time.perf_counter()
        for _ in range(10):
            wm_update()
        t_wm = (time.perf_counter() - t) / 10
        t = time.perf_counter()
        boundary()
        t_bd = time.perf_counter() - t
        if i:  # the first round warms up
            wm.append(t_wm)
            bd.append(t_bd)
    wm_s, bd_s = statistics.median(wm), statistics.median(bd)
    updates = int(cfg.collector.total_frames * cfg.optim.train_ratio / (B * T))
    print(json.dumps({"latent_dim": parts.state_dim + parts.belief_dim, "batch": B, "seq_len": T,
                      "members": args.members, "ensemble_updates": args.ensemble_updates,
                      "candidates": args.candidates, "score_steps": args.score_steps, "num_envs": N,
                      "repeats": args.repeats, "wm_update_s": round(wm_s, 5), "boundary_s": round(bd_s, 4),
                      "updates_per_task": updates, "boundary_ratio": round(bd_s / wm_s, 2),
                      "overhead_ratio": round(bd_s / wm_s / max(updates, 1), 4)}))


if __name__ == "__main__":
    main()
