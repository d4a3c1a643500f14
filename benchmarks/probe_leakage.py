"""How much a probe "finds" distractors in a latent that holds only the task's factors.

The latent here is the ground truth itself: the true MIST factors of the factored POMDP, read
from rollouts of the oracle and of a random policy. A distractor is independent of them, so an
honest probe should score it near 0. Splitting steps at random (steps of one episode on both
sides) lets the probe read the static factors (the goal) as an episode label and look the
distractor up; splitting by episode does not. Prints one JSON line per spec and policy.

``--history K`` adds a second latent: the true MIST factors of the last ``K + 1`` steps. A
recurrent belief remembers such a history, and a distractor driven by the same action as a task
factor (the default spec's lamp moves with ``action:0``, like ``agent_x``) can be reconstructed
from it: what a "minimal" belief can still be made to carry.

``--sufficient`` adds the other side: a latent that holds a *minimal sufficient statistic* of the reward
and nothing else. For a ``distance`` reward that is the vector of pair differences (on the default spec
``agent - goal``, 2 numbers): the reward is a function of it, and so are its next values under any action
away from the walls. The line reports what a probe finds of each MIST factor in it: what a latent that is
minimal in the information sense would score on the per-factor targets. (A ``target`` reward's statistic
is the reward parents themselves, so the line is only printed for ``distance`` rewards.)

    python benchmarks/probe_leakage.py [--specs default distractors chain] [--episodes 64] [--history 8]
    python benchmarks/probe_leakage.py --specs default distractors --sufficient
"""

import argparse
import json

import torch

from mist_torchrl.envs import FactoredPOMDPEnv
from mist_torchrl.evaluation import OraclePolicy
from mist_torchrl.evaluation.probes import probe_r2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--specs", nargs="+", default=["default", "distractors", "chain"])
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--steps", type=int, default=800, help="probe fitting steps")
    parser.add_argument("--history", type=int, default=0, help="also probe the MIST factors of the last K+1 steps")
    parser.add_argument("--sufficient", action="store_true",
                        help="also probe every factor from the reward's pair differences (distance rewards)")
    args = parser.parse_args()
    for spec in args.specs:
        env = FactoredPOMDPEnv(spec, num_envs=args.episodes)
        names = list(env.factor_names)
        mist = [names.index(n) for n in env.mist_factors]
        for policy_name, policy in (("oracle", OraclePolicy(env)), ("random", None)):
            env.set_seed(1)
            rollout = env.rollout(env.spec_.episode_length, policy=policy, break_when_any_done=False)
            factors = rollout.get("state_factors").reshape(-1, len(names))
            episodes = torch.arange(args.episodes).repeat_interleave(rollout.shape[1])
            by_step = probe_r2(factors[:, mist], factors, names=names, steps=args.steps)
            by_episode = probe_r2(factors[:, mist], factors, names=names, steps=args.steps, groups=episodes)
            distractors = [n for n in names if n not in env.mist_factors]
            print(json.dumps({"benchmark": "probe_leakage", "spec": spec, "policy": policy_name,
                              "latent": "true MIST factors", "distractor_r2_split_by_step":
                              {n: round(by_step[n], 3) for n in distractors},
                              "distractor_r2_split_by_episode": {n: round(by_episode[n], 3) for n in distractors}}))
            if args.history:
                mist_steps = rollout.get("state_factors")[..., mist]  # [episodes, T, |MIST|]
                lagged = [torch.cat([mist_steps[:, :1].expand(-1, k, -1), mist_steps[:, :-k]], 1) if k else mist_steps
                          for k in range(args.history + 1)]  # the first step repeated before the episode start
                history = torch.cat(lagged, -1).reshape(-1, len(mist) * (args.history + 1))
                with_history = probe_r2(history, factors, names=names, steps=args.steps, groups=episodes)
                print(json.dumps({"benchmark": "probe_leakage", "spec": spec, "policy": policy_name,
                                  "latent": f"true MIST factors, last {args.history + 1} steps",
                                  "distractor_r2_split_by_episode": {n: round(with_history[n], 3)
                                                                     for n in distractors}}))


            if args.sufficient and env.spec_.reward_kind == "distance":
                pairs = [(names.index(a), names.index(b)) for a, b in env.spec_.reward_pairs]
                offset = torch.stack([factors[:, a] - factors[:, b] for a, b in pairs], -1)
                from_offset = probe_r2(offset, factors, names=names, steps=args.steps, groups=episodes)
                from_mist = probe_r2(factors[:, mist], factors, names=names, steps=args.steps, groups=episodes)
                print(json.dumps({"benchmark": "probe_leakage", "spec": spec, "policy": policy_name,
                                  "latent": "reward pair differences (a minimal sufficient statistic)",
                                  "mist_factor_r2_split_by_episode": {n: round(from_offset[n], 3)
                                                                      for n in env.mist_factors},
                                  "mist_factor_r2_from_true_mist_factors": {n: round(from_mist[n], 3)
                                                                            for n in env.mist_factors},
                                  "distractor_r2_split_by_episode": {n: round(from_offset[n], 3)
                                                                     for n in distractors}}))


if __name__ == "__main__":
    main()
