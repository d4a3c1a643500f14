"""Cost of the curriculum's per-batch work (issue 30) as a fraction of one learner update.

Per collector batch the disagreement curriculum (:mod:`mist_torchrl.curriculum`) does, on top of the learner's
updates: one update of its ensemble of ``--members`` one-step latent predictors ``f_m(s, a) -> s'``
(:class:`~mist_torchrl.exploration.EnsembleMLP` fitted by :class:`~mist_torchrl.exploration.EnsembleLoss`, Adam;
``--hidden`` x ``--depth``, Plan2Explore's sizes in the repo by default) on the latent transitions of the replay
sample the world-model update used (its detached posterior ``replay_context``: ``s = [state, belief]`` at ``t``,
``a`` the action from ``t``, the target ``[state, belief]`` at ``t + 1``, no second posterior pass), and the
scoring: for each of ``--pairs`` env-task pairs, a no-grad posterior pass of the world model (first-observation
posterior, encoder, RSSM rollout, reward head) over a ``[--score-rows, seq_len]`` sample of that pair's buffer,
``Delta_T`` (:func:`~mist_torchrl.curriculum.ensemble_disagreement` of the ensemble on its latent transitions) plus
the reward head's two-hot NLL there (Eq. 6's reward term), then :func:`~mist_torchrl.curriculum.choose_task`. The
reference is one learner update of the recipe's default agent as ``benchmarks/update_cost.py`` builds it (world
model + actor + value + the MIST terms, the recipe's optimizer, TorchRL's ``DreamerV3OptimizationStepper``, eager;
``optim.compile=networks|world_model|losses`` compiles the learner's parts as the recipe does, the curriculum stays
eager). Replay sampling is left out of both sides (the pairs' samples are env rollouts of the same env, made once:
the cost does not depend on which task a sample comes from).

The three parts run interleaved in one process (so machine load hits them alike), after 3 warm-up rounds; prints
one JSON line with the sizes (latent dim, batch, seq_len, members, pairs, ensemble width and parameters), the
medians ``wm_update_s``, ``ensemble_update_s``, ``scoring_s`` (``scoring_posterior_s``: its posterior passes
alone), ``overhead_ratio = (ensemble_update_s / --ensemble-every + scoring_s / --score-every) / wm_update_s``
(issue 30's target: <= 0.1), and ``updates_per_batch`` (the learner updates one collector batch gets at
``optim.train_ratio``) with ``overhead_per_batch = overhead_ratio / updates_per_batch``: the same overhead against
all of a batch's updates.

Cheaper variants, none of them the default: ``--ensemble-every k`` / ``--score-every k`` (that part once every
``k`` batches, amortised), ``--score-rows n`` (smaller scoring samples), ``--score-from context`` (no posterior
pass: each pair is scored on its share of the rows of the learner's own sample, the reading where one buffer with a
task key is sampled stratified by pair, so the learner's posterior already covers every pair), ``--hidden``.

    python benchmarks/curriculum_cost.py [--repeats 30] [--members 5] [--pairs 3] [--hidden 256] [overrides ...]
    python benchmarks/curriculum_cost.py preset=debug
    python benchmarks/curriculum_cost.py --score-from context --hidden 64   # cheaper variants, not the default
"""

import argparse
import json
import statistics
import time

import torch
from _common import DREAMER_PRESETS, PROBING, build_agent, build_env, build_optimizer, settings
from tensordict import TensorDict
from torchrl.objectives.dreamer_v3 import two_hot_cross_entropy
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3OptimizationStepper

from mist_torchrl import keys
from mist_torchrl.curriculum import choose_task, ensemble_disagreement
from mist_torchrl.exploration import EnsembleLoss, EnsembleMLP
from mist_torchrl.training import REGIONAL_COMPILE, compile_regions

LATENT, NEXT_LATENT = "latent", ("next", "latent")


def transitions(state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor) -> TensorDict:
    """The one-step latent transitions of ``[B, T]`` posterior latents (``state``, ``belief`` after each step's
    observation, the ``("next", ...)`` entries of the rollout) and the sample's actions: ``[B, T - 1]`` inputs
    ``[s_t, h_t]``, actions ``a_t`` and targets ``[s_{t+1}, h_{t+1}]``, detached."""
    latent = torch.cat([state, belief], -1).detach()
    return TensorDict({LATENT: latent[:, :-1], keys.ACTION: action[:, 1:], NEXT_LATENT: latent[:, 1:]},
                      batch_size=[latent.shape[0], latent.shape[1] - 1])


def main() -> None:
    p2e = PROBING["plan2explore"]  # the repo's Plan2Explore ensemble (recipes/config/probing)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--members", type=int, default=p2e["members"], help="ensemble members M (paper: 5)")
    parser.add_argument("--pairs", type=int, default=3, help="env-task pairs scored per batch")
    parser.add_argument("--hidden", type=int, default=p2e["hidden"], help="ensemble hidden width")
    parser.add_argument("--depth", type=int, default=p2e["depth"], help="ensemble hidden layers")
    parser.add_argument("--lr", type=float, default=3e-4, help="ensemble Adam learning rate (cost-neutral)")
    parser.add_argument("--score-rows", type=int, default=None,
                        help="sequences per pair's scoring sample (default: replay_buffer.batch_size, the update's)")
    parser.add_argument("--ensemble-every", type=int, default=1,
                        help="one ensemble update every this many collector batches (amortised in overhead_ratio)")
    parser.add_argument("--score-every", type=int, default=1,
                        help="score the pairs every this many collector batches (amortised in overhead_ratio)")
    parser.add_argument("--score-from", choices=("posterior", "context"), default="posterior",
                        help="posterior: a posterior pass over each pair's own sample (default); context: the "
                             "learner's sample's posterior, its rows split among the pairs (no extra pass)")
    parser.add_argument("overrides", nargs="*", help="recipe overrides, e.g. preset=debug networks.hidden_dim=128")
    args = parser.parse_args()
    for name in ("repeats", "pairs", "hidden", "ensemble_every", "score_every"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.members < 2:
        parser.error("--members must be >= 2 (disagreement is the members' variance)")
    if args.depth < 0:
        parser.error("--depth must be >= 0")
    try:  # mist_dreamer.py's defaults (preset=default, env=factored: benchmarks/_common.py) with the overrides
        cfg = settings(args.overrides, presets=DREAMER_PRESETS)
    except ValueError as err:
        parser.error(str(err))
    if cfg.optim.compile is True:
        parser.error("optim.compile=true (the whole learner step) is measured by benchmarks/compile_cost.py; "
                     f"valid here: false, {', '.join(REGIONAL_COMPILE)}")
    B, T = cfg.replay_buffer.batch_size, cfg.replay_buffer.seq_len
    if args.score_from == "context":
        if args.score_rows is not None:
            parser.error("--score-rows: with --score-from context each pair scores its share of the learner's rows")
        if B < args.pairs:
            parser.error(f"--score-from context splits replay_buffer.batch_size={B} rows among --pairs={args.pairs}")
        rows = B // args.pairs  # at least; the first B % pairs groups get one more
    else:
        rows = B if args.score_rows is None else args.score_rows
    if rows < 1:
        parser.error("--score-rows must be >= 1")
    if T < 2:
        parser.error("replay_buffer.seq_len must be >= 2 (one-step transitions)")

    # The learner, as benchmarks/update_cost.py's "mist" variant (the recipe's default agent and optimizer).
    torch.manual_seed(0)
    env = build_env(cfg, num_envs=max(B, rows), seed=0)
    parts = build_agent(cfg, env, torch.device("cpu"))
    compile_regions(cfg.optim.compile, parts.loss)
    stepper = DreamerV3OptimizationStepper(parts.loss, build_optimizer(cfg, parts), parts.target_updater,
                                           compile_train_step=False, cudagraph=False)
    structure_loss = getattr(parts.loss, "structure_loss", None)
    if structure_loss is not None:
        structure_loss.set_progress(0.5)  # every term active
    sample = env.rollout(T)[:B]
    sample.update(parts.sample_template(B, T))
    pair_samples = []
    for _ in range(args.pairs):  # each pair's buffer sample: [rows, T], the state/belief template as the learner's
        pair = env.rollout(T)[:rows]
        pair.update(parts.sample_template(rows, T))
        pair_samples.append(pair)

    # The curriculum: ensemble on [state, belief, action] -> [state, belief]; the world model's posterior and reward
    # head (its own modules: first-observation posterior, encoder, RSSM rollout, reward logits; no decoder).
    latent_dim = parts.state_dim + parts.belief_dim
    state_key, belief_key = ("next", keys.STATE), ("next", keys.BELIEF)
    action_dim = sample.get(keys.ACTION).shape[-1]
    ensemble = EnsembleMLP(in_dim=latent_dim + action_dim, out_dim=latent_dim, members=args.members,
                           hidden=args.hidden, depth=args.depth)
    ensemble_loss = EnsembleLoss(ensemble, in_keys=(LATENT, keys.ACTION), target_key=NEXT_LATENT)
    ensemble_optimizer = torch.optim.Adam(ensemble.parameters(), lr=args.lr)
    model_loss = parts.loss.model_loss
    reward_logits = ("next", model_loss.tensor_keys.reward_logits)
    posterior = parts.world_model.select_subsequence(out_keys=[reward_logits])
    reward_head = parts.world_model.select_subsequence(in_keys=[state_key, belief_key], out_keys=[reward_logits])
    row_groups = torch.arange(B).tensor_split(args.pairs)  # exactly --pairs groups
    replay_context = parts.loss.tensor_keys.replay_context
    generator = torch.Generator().manual_seed(0)

    def wm_update(batch):
        stepper.step(None, batch)  # writes the detached posterior under replay_context
        return batch

    def ensemble_update(batch):
        context = batch.get(replay_context)
        data = transitions(context.get(keys.STATE), context.get(keys.BELIEF), batch.get(keys.ACTION))
        loss = ensemble_loss(data)["loss_ensemble"]
        ensemble_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        ensemble_optimizer.step()

    def pair_score(out):  # Eq. 6 on one pair's posterior: Delta_T + the reward head's NLL
        data = transitions(out.get(state_key), out.get(belief_key), out.get(keys.ACTION))
        delta = ensemble_disagreement(ensemble(torch.cat([data.get(LATENT), data.get(keys.ACTION)], -1)))
        nll = two_hot_cross_entropy(out.get(reward_logits), out.get(("next", keys.REWARD)),
                                    model_loss.reward_bins).mean()
        return delta + nll

    @torch.no_grad()
    def score(batch, posterior_times):
        scores = []
        if args.score_from == "posterior":  # a posterior pass over each pair's own sample
            for pair in pair_samples:
                start = time.perf_counter()
                out = posterior(pair.select(*posterior.in_keys, ("next", keys.REWARD), strict=False).clone(False))
                posterior_times.append(time.perf_counter() - start)
                scores.append(pair_score(out))
        else:  # the learner's posterior, its rows split among the pairs (a sample stratified by pair)
            context = batch.get(replay_context)
            for group in row_groups:
                out = TensorDict({state_key: context.get(keys.STATE)[group], belief_key: context.get(keys.BELIEF)[group],
                                  keys.ACTION: batch.get(keys.ACTION)[group],
                                  ("next", keys.REWARD): batch.get(("next", keys.REWARD))[group]},
                                 batch_size=[len(group), T])
                scores.append(pair_score(reward_head(out)))
        return choose_task(torch.stack(scores), [rows * T] * args.pairs, generator=generator)

    times = {"wm_update": [], "ensemble_update": [], "scoring": [], "scoring_posterior": []}
    for i in range(args.repeats + 3):
        start = time.perf_counter()
        batch = wm_update(sample.clone())
        wm_s = time.perf_counter() - start
        start = time.perf_counter()
        ensemble_update(batch)
        ensemble_s = time.perf_counter() - start
        posterior_times = []
        start = time.perf_counter()
        score(batch, posterior_times)
        scoring_s = time.perf_counter() - start
        if i >= 3:  # warm-up
            for name, value in (("wm_update", wm_s), ("ensemble_update", ensemble_s), ("scoring", scoring_s),
                                ("scoring_posterior", sum(posterior_times))):
                times[name].append(value)
    med = {name: statistics.median(values) for name, values in times.items()}
    overhead = med["ensemble_update"] / args.ensemble_every + med["scoring"] / args.score_every
    updates_per_batch = cfg.collector.frames_per_batch * cfg.optim.train_ratio / (B * T)
    ratio = overhead / med["wm_update"]
    print(json.dumps({
        "benchmark": "curriculum_cost", "latent_dim": latent_dim, "state_dim": parts.state_dim,
        "belief_dim": parts.belief_dim, "action_dim": action_dim, "batch": B, "seq_len": T, "score_rows": rows,
        "members": args.members, "pairs": args.pairs, "ensemble_hidden": args.hidden, "ensemble_depth": args.depth,
        "ensemble_params": sum(p.numel() for p in ensemble.parameters()),
        "wm_params": sum(p.numel() for p in parts.loss.parameters()), "ensemble_every": args.ensemble_every,
        "score_every": args.score_every, "score_from": args.score_from,
        "optim_compile": cfg.optim.compile, "repeats": args.repeats,
        "wm_update_s": round(med["wm_update"], 5), "ensemble_update_s": round(med["ensemble_update"], 5),
        "scoring_s": round(med["scoring"], 5), "scoring_posterior_s": round(med["scoring_posterior"], 5),
        "overhead_ratio": round(ratio, 4), "updates_per_batch": updates_per_batch,
        "overhead_per_batch": round(ratio / updates_per_batch, 5), "torch_threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
