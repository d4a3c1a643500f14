"""Do latent blocks align with the world's independent factors? Stock vs independent-block RSSM.

Trains only the DreamerV3 world model (TorchRL's ``DreamerV3ModelLoss``) on
random-action data of a built-in factored POMDP, then probes every latent block
(belief slice + categorical group) for every true factor (2-layer MLP, fit on
40%, R^2 on the held-out 60%). Prints one JSON line per variant with the
block x factor R^2 matrix and two summaries: ``top_block_r2`` (per factor, the
best single block) and ``second_block_r2`` (the runner-up: how much of the
factor leaks into another block).

    python benchmarks/block_alignment.py [--variants stock independent] [--blocks 16] [--updates 1500]
"""

import argparse
import json
import time

import torch
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3Optimizer

from mist_torchrl import keys
from mist_torchrl.envs import load_spec, make_env
from mist_torchrl.evaluation.probes import probe_r2
from mist_torchrl.world_model import latent_blocks, make_dreamer_v3


def run(variant: str, args) -> dict:
    torch.manual_seed(args.seed)
    env = make_env("factored", task=args.task, num_envs=64, seed=args.seed)
    names = list(load_spec(args.task).factor_names)
    state_dim = args.categoricals * args.classes
    parts = make_dreamer_v3(obs_key="observation", obs_shape=tuple(env.observation_spec["observation"].shape[1:]),
                            action_spec=env.action_spec, hidden_dim=64, rnn_hidden_dim=64,
                            num_categoricals=args.categoricals, num_classes=args.classes, obs_embed_dim=64,
                            num_blocks=args.blocks, independent_blocks=variant == "independent")
    steps = args.frames // 64
    with torch.no_grad():
        data = env.rollout(steps, break_when_any_done=False)  # [64, steps], uniform random actions
    model_loss = parts.loss.model_loss
    optimizer = DreamerV3Optimizer(model_loss.parameters(), lr=3e-3, warmup_steps=100)
    B, T = 16, 16
    # Slices stay within one episode: the rollout resets each env every episode_length steps.
    length = load_spec(args.task).episode_length
    starts = torch.tensor([t for t in range(steps - T + 1) if t % length <= length - T])
    start = time.perf_counter()
    for _ in range(args.updates):
        env_index = torch.randint(64, (B,))
        t0 = starts[torch.randint(len(starts), (B,))]
        sample = data[env_index[:, None], t0[:, None] + torch.arange(T)].clone()
        sample.update(parts.sample_template(B, T))
        terms, _ = model_loss(sample)
        optimizer.zero_grad()
        sum(v for k, v in terms.items() if k.startswith("loss_")).backward()
        optimizer.step()
    train_s = time.perf_counter() - start
    with torch.no_grad():  # fresh random factor configurations, encoded by the trained posterior
        probe = make_env("factored", task=args.task, num_envs=64, seed=args.seed + 1000).rollout(
            200, break_when_any_done=False)
        probe.update(parts.sample_template(64, 200))
        _, posterior = model_loss(probe)
    latent = torch.cat([posterior.get(("next", keys.STATE)), posterior.get(("next", keys.BELIEF))], -1).flatten(0, 1)
    factors = probe.get(("next", keys.STATE_FACTORS)).flatten(0, 1)
    pick = torch.randperm(latent.shape[0], generator=torch.Generator().manual_seed(0))[: args.probe_samples]
    episodes = torch.arange(64).repeat_interleave(200)  # each probe env runs one 200-step episode
    latent, factors, episodes = latent[pick], factors[pick], episodes[pick]
    blocks = latent_blocks(state_dim=state_dim, belief_dim=64, num_blocks=args.blocks)
    matrix = {f"block {b}": probe_r2(latent[:, blocks == b], factors, names=names, steps=800, groups=episodes)
              for b in range(args.blocks)}
    full = probe_r2(latent, factors, names=names, steps=800, groups=episodes)
    ranked = {n: sorted((row[n] for row in matrix.values()), reverse=True) for n in names}
    return {
        "benchmark": "block_alignment", "variant": variant, "task": args.task, "seed": args.seed,
        "blocks": args.blocks, "updates": args.updates, "train_s": round(train_s, 1),
        "full_r2": {n: round(v, 3) for n, v in full.items()},
        "top_block_r2": {n: round(r[0], 3) for n, r in ranked.items()},
        "second_block_r2": {n: round(r[1], 3) for n, r in ranked.items()},
        "matrix": {b: {n: round(v, 3) for n, v in row.items()} for b, row in matrix.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=["stock", "independent"], choices=["stock", "independent"])
    parser.add_argument("--task", default="default")
    parser.add_argument("--blocks", type=int, default=16)
    parser.add_argument("--categoricals", type=int, default=16)
    parser.add_argument("--classes", type=int, default=4)
    parser.add_argument("--updates", type=int, default=1500)
    parser.add_argument("--frames", type=int, default=40000)
    parser.add_argument("--probe-samples", type=int, default=6000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for variant in args.variants:
        print(json.dumps(run(variant, args)), flush=True)


if __name__ == "__main__":
    main()
