"""Cost of the probing phase (issue 11): env steps/s of each exploration method's collection next to plain
collection, the time of one skill / SAC update and of one plain DreamerV3 world-model update.

One process, the probing table's default sizes (``recipes/config/probing``, factored ``probe_mass`` unless
overridden; copied in ``benchmarks/_common.py`` as ``PROBING``), every part through the code the probing table runs:

- ``random``: uniform random actions through :func:`mist_torchrl.exploration.collect` (the same
  TorchRL ``Collector`` path every method uses; also Curious Replay's collection);
- ``diayn``, ``metra``, ``plan2explore``: the method's policy through the same path, with its per-batch skill
  updates (``SkillLibrary.train_on``: SAC + skill loss, ``skills.utd_ratio`` updates per env step);
- ``metra_latent``: ``metra`` reading the latent of a world model of its own, trained in ``train_on`` at
  ``skills.latent_updates_per_frame`` (the probing table's ``skills.input=latent``); its ``update_ms`` includes
  those world-model updates, counted in ``latent_updates_per_batch``;
- ``mist_probing``: mist's probing phase on the METRA library (:func:`~mist_torchrl.exploration.scoring.
  mist_probing`: the joint scoring rollouts, the segment encoder's training, then the kept skill's steps), at
  its size in a ``budget.frames`` run (``mist.rollout_length`` / ``segment_window`` resolved as the recipes do);
  mist's library phase is the ``metra`` row;
- ``world_model``: one update of the DreamerV3 world model that ``exploration.train_world_model`` trains (model loss
  only, ``world_model.batch_size`` x ``world_model.seq_len``), on the random rows.

Each repeat runs every method once in turn (interleaved, after one untimed warm-up batch each; the libraries keep
training across repeats, as in a run), then ``--wm-updates`` world-model updates. Prints one JSON line: per method
``steps_per_s`` (env steps over the wall time, updates included), ``env_steps_per_s`` (without the update time),
``update_ms`` (``train_on``'s time per SAC + skill update) and ``updates_per_batch``; ``mist_probing.encoder_s``
(the scoring encoder's training, ``score_skills``); ``world_model_update_ms``; the ratios to plain
collection and the sizes, torch threads and cores. Medians over repeats.

    OMP_NUM_THREADS=1 python benchmarks/probing_cost.py [--repeats 5] [--batches 4] [overrides ...]
    python benchmarks/probing_cost.py --quick          # tiny sizes, one repeat: what the test runs
"""

import argparse
import json
import os
import statistics
import time

import torch
from _common import PROBING, build_agent, build_env, settings

from mist_torchrl import exploration, keys
from mist_torchrl.exploration.latent import LatentWorldModel
from mist_torchrl.policies.adaptation import WorldModelAdapter
from mist_torchrl.training.replay import replay_keys

QUICK = ["budget.num_envs=4", "budget.frames_per_batch=80", "budget.frames=4000", "mist.candidates=2",
         "mist.rollout_length=24", "skills.num_cells=32",
         "skills.batch_size=32", "mist.encoder_updates=5", "mist.encoder_hidden=32", "plan2explore.hidden=32",
         "plan2explore.members=2", "world_model.batch_size=4", "world_model.seq_len=8", "networks.hidden_dim=16",
         "networks.rnn_hidden_dim=16", "networks.num_categoricals=4", "networks.num_classes=4",
         "networks.obs_embed_dim=16", "networks.num_blocks=4"]


class TimedCall:
    """A function with the wall time spent in it (here ``exploration.scoring.score_skills``: the segment encoder's
    training inside ``mist_probing``, which its module looks up at call time)."""

    def __init__(self, fn):
        self.fn, self.seconds = fn, 0.0

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start


class TimedUpdates:
    """``on_batch`` for :func:`exploration.collect`: the library's ``train_on``, with its wall time and update count."""

    def __init__(self, library):
        self.library, self.seconds, self.updates, self.latent_updates = library, 0.0, 0, 0

    def __call__(self, batch):
        latent = self.library.latent
        before, latent_before, start = self.library.updates, latent.updates if latent else 0, time.perf_counter()
        self.library.train_on(batch)
        self.seconds += time.perf_counter() - start
        self.updates += self.library.updates - before
        self.latent_updates += (latent.updates - latent_before) if latent else 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batches", type=int, default=4, help="collector batches per method and repeat")
    parser.add_argument("--wm-updates", type=int, default=10, help="world-model updates timed per repeat")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one repeat (a smoke test)")
    parser.add_argument("overrides", nargs="*", help="probing-recipe overrides, e.g. budget.num_envs=16")
    args = parser.parse_args()
    if args.quick:
        args.repeats, args.batches, args.wm_updates = 1, 1, 2
    try:  # probing_table.py's defaults (benchmarks/_common.py: PROBING) with the overrides
        cfg = settings([*(QUICK if args.quick else []), *args.overrides], defaults=PROBING, env=None)
    except ValueError as err:
        parser.error(str(err))
    torch.manual_seed(0)
    b, s, m, w = cfg.budget, cfg.skills, cfg.mist, cfg.world_model
    env = build_env(cfg, num_envs=b.num_envs, seed=0)
    spec = env.base_env.spec_
    obs_dim = int(env.observation_spec[keys.OBSERVATION].shape[-1])
    # The probing table's world model: plain DreamerV3 (MIST off) of networks.* / loss.*.
    keep = replay_keys(build_agent(cfg, env, "cpu", mist=False).loss)
    factors = exploration.choose_factors(m.factors, spec)
    lengths = exploration.resolve_mist_lengths(env, factors=factors, segment_length=m.segment_length,
                                               rollout_length=m.rollout_length, segment_window=m.segment_window)
    encoder = exploration.resolve_scoring_encoder(m.scoring_encoder, scoring=m.scoring, separability_weight=0.0)
    scoring = exploration.scoring_frames(m.scoring, candidates=m.candidates, factors=len(factors), num_envs=b.num_envs,
                                         rollout_length=lengths["rollout_length"])
    split = exploration.mist_phase_frames(b.frames, frames_per_batch=b.frames_per_batch,
                                          probing_fraction=m.probing_fraction, scoring=scoring)
    if split["probing"] < 0:
        raise SystemExit(f"the scoring rollouts do not fit mist's share of budget.frames: {split}")
    sac = {"num_cells": s.num_cells, "depth": s.depth, "lr": s.lr, "gamma": s.gamma, "tau": s.tau,
           "alpha_init": s.alpha_init, "batch_size": s.batch_size, "buffer_size": s.buffer_size,
           "utd_ratio": s.utd_ratio, "device": "cpu"}
    p = cfg.plan2explore
    libraries = {name: exploration.SkillLibrary(name, obs_dim, env.action_spec, skill_dim=s.dim, every=s.every, **sac)
                 for name in exploration.SKILL_LIBRARIES}
    # skills.input=latent: the explorer's own plain DreamerV3 world model (from the global RNG), as the recipe builds it
    latent = LatentWorldModel(build_agent(cfg, env, "cpu", mist=False), updates_per_frame=s.latent_updates_per_frame,
                              batch_size=w.batch_size, seq_len=w.seq_len, model_lr=w.model_lr, size=b.frames + 1,
                              device=torch.device("cpu"))
    libraries["metra_latent"] = exploration.SkillLibrary("metra", obs_dim, env.action_spec, skill_dim=s.dim,
                                                         every=s.every, latent=latent, **sac)
    libraries["plan2explore"] = exploration.DisagreementExplorer(obs_dim, env.action_spec, members=p.members,
                                                                 ensemble_hidden=p.hidden, ensemble_depth=p.depth,
                                                                 **sac)
    frames = args.batches * b.frames_per_batch
    score_time = TimedCall(exploration.score_skills)
    exploration.scoring.score_skills = score_time  # times the encoder part of mist_probing; the same function runs
    random_data = exploration.ExplorationData()

    def collect(name: str, frames: int) -> dict:
        """One timed collection of ``frames`` env steps by ``name``."""
        if name == "random":
            start = time.perf_counter()
            exploration.collect(env, None, frames, frames_per_batch=b.frames_per_batch, data=random_data, keep=keep)
            return {"seconds": time.perf_counter() - start, "frames": frames, "update_s": 0.0, "updates": 0}
        if name == "mist_probing":
            data, start, encoder_before = exploration.ExplorationData(), time.perf_counter(), score_time.seconds
            exploration.mist_probing(
                libraries[m.library], env, split["probing"], data=data, candidates=m.candidates, factors=factors,
                rollout_length=lengths["rollout_length"], segment_length=m.segment_length, segment_at=m.segment_at,
                keep_skills=m.keep, encoder_dim=m.encoder_dim, encoder_hidden=m.encoder_hidden,
                encoder_updates=m.encoder_updates, encoder_lr=m.encoder_lr, frames_per_batch=b.frames_per_batch,
                keep=keep, scoring=m.scoring, scoring_encoder=encoder, segment_window=lengths["segment_window"],
                scoring_split=exploration.resolve_scoring_split(m.scoring_split, scoring=m.scoring,
                                                                num_envs=env.batch_size[0]))
            return {"seconds": time.perf_counter() - start, "frames": data.frames,
                    "update_s": score_time.seconds - encoder_before, "updates": 0}
        library, timed = libraries[name], TimedUpdates(libraries[name])
        start = time.perf_counter()
        exploration.collect(library.make_env(env), library.actor, frames, frames_per_batch=b.frames_per_batch,
                            data=exploration.ExplorationData(), on_batch=timed, keep=keep)
        return {"seconds": time.perf_counter() - start, "frames": frames, "update_s": timed.seconds,
                "updates": timed.updates, "latent_updates": timed.latent_updates}

    methods = ["random", "diayn", "metra", "metra_latent", "mist_probing", "plan2explore"]
    for name in methods:  # warm-up: one batch each (mist: its whole phase), untimed; the libraries start training
        collect(name, b.frames_per_batch)
    torch.manual_seed(0)
    adapter = WorldModelAdapter(build_agent(cfg, env, "cpu", mist=False), batch_size=w.batch_size, seq_len=w.seq_len,
                                size=(args.repeats + 1) * frames + b.frames_per_batch + 1, model_lr=w.model_lr,
                                device="cpu")
    runs = {name: [] for name in methods}
    wm_times, fed = [], 0
    for _ in range(args.repeats):
        for name in methods:
            runs[name].append(collect(name, frames))
        for batch in random_data.batches[fed:]:  # the world model replays the random rows collected so far
            adapter.extend(batch)
        fed = len(random_data.batches)
        adapter.update(1)  # warm-up
        for _ in range(args.wm_updates):
            start = time.perf_counter()
            adapter.update(1)
            wm_times.append(time.perf_counter() - start)

    def med(values):
        return statistics.median(values)

    result = {}
    for name, reps in runs.items():
        row = {"steps_per_s": round(med([r["frames"] / r["seconds"] for r in reps]), 1),
               "env_steps_per_s": round(med([r["frames"] / (r["seconds"] - r["update_s"]) for r in reps]), 1),
               "frames": reps[0]["frames"], "seconds": round(med([r["seconds"] for r in reps]), 3)}
        if name == "mist_probing":
            row["encoder_s"] = round(med([r["update_s"] for r in reps]), 3)
        if name in libraries:
            row["update_ms"] = round(med([1e3 * r["update_s"] / r["updates"] for r in reps]), 3)
            row["updates_per_batch"] = round(med([r["updates"] for r in reps]) / args.batches, 1)
        if name == "metra_latent":
            row["latent_updates_per_batch"] = round(med([r["latent_updates"] for r in reps]) / args.batches, 1)
        result[name] = row
    plain = result["random"]["steps_per_s"]
    for row in result.values():
        row["ratio_to_random"] = round(row["steps_per_s"] / plain, 4)
    n = cfg.networks
    print(json.dumps({
        "benchmark": "probing_cost", "env": f"factored/{spec.name}", **result,
        "world_model_update_ms": round(1e3 * med(wm_times), 3),
        "sizes": {"num_envs": b.num_envs, "frames_per_batch": b.frames_per_batch, "batches_per_repeat": args.batches,
                  "budget_frames": b.frames, "mist_phase_frames": split, "mist_lengths": lengths,
                  "mist_scoring": m.scoring, "mist_scoring_encoder": encoder, "mist_candidates": m.candidates,
                  "mist_encoder_updates": m.encoder_updates, "skill_dim": s.dim, "skill_num_cells": s.num_cells,
                  "skill_batch_size": s.batch_size, "utd_ratio": s.utd_ratio,
                  "latent_updates_per_frame": s.latent_updates_per_frame,
                  "plan2explore_members": p.members, "world_model_batch": w.batch_size,
                  "world_model_seq_len": w.seq_len, "hidden_dim": n.hidden_dim, "rnn_hidden_dim": n.rnn_hidden_dim,
                  "state_dim": n.num_categoricals * n.num_classes},
        "repeats": args.repeats, "world_model_updates_timed": len(wm_times), "quick": args.quick,
        "torch_threads": torch.get_num_threads(), "cores": len(os.sched_getaffinity(0)),
    }))
    env.close()


if __name__ == "__main__":
    main()
