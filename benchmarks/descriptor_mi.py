"""What MINE's MI term does to the mask when the task descriptor ``g`` varies across the data (issue 30).

In one task the descriptor is constant, so ``MI(m * s, g)`` with ``g = [task, symlog reward]`` is the MI with the
reward. Pooled over a task sequence, ``g`` names the task, and the MI term could pay the mask for keeping whatever
tells the tasks apart, whether or not a reward reads it. This study fits the recipe's structure objective
(:class:`~mist_torchrl.structure.MistStructureLoss` at the recipe's weights: sufficiency 1, MI 0.1, sparsity 1,
cosine schedules from 10% of training) on a latent that *is* the ground truth: each coordinate one factor of the
sequence (the union of the tasks' factors, 0 where a task does not have the factor, standardised over the pooled
data), from random-policy rollouts of each task. A coordinate kept is then a factor kept, and the mask can be read
against each task's true MIST set.

Conditions (each over ``--seeds`` fits):

- ``own``: each task's data alone, ``g`` the reward (what ``recipes/task_sequence.py`` does: each task's structure
  loss sees its own buffer);
- ``pooled_task``: every task's data, ``g = [one-hot task, symlog reward]``;
- ``pooled_reward``: every task's data, ``g`` = the reward alone;
- ``pooled_no_mi``: every task's data, MI weight 0 (sufficiency and sparsity only).

The pooled conditions predict each sample's reward from the masked latent with one reward head, so the sufficiency
term also sees several tasks' rewards. Prints one JSON line per condition: the fraction of fits that keep each
factor, each task's MIST set, and the final MI estimate.

    python benchmarks/descriptor_mi.py [--sequence object|move|pair] [--seeds 3] [--updates 2000] [--mi-weight 0.1]
"""

from __future__ import annotations

import argparse
import json
import warnings

import torch
from tensordict import TensorDict

from mist_torchrl.envs import FactoredPOMDPEnv
from mist_torchrl.envs.sequences import SEQUENCES, sequence_specs
from mist_torchrl.structure import MistStructure, MistStructureLoss

CONDITIONS = ("own", "pooled_task", "pooled_reward", "pooled_no_mi")


def rollouts(specs, *, episodes: int, seed: int):
    """Per task: the factor values on the union of the tasks' factors, actions, rewards, as ``[E, T, .]``."""
    names: list[str] = []
    for spec in specs:
        names += [n for n in spec.factor_names if n not in names]
    data = []
    for i, spec in enumerate(specs):
        env = FactoredPOMDPEnv(spec, num_envs=episodes)
        env.set_seed(seed + i)
        td = env.rollout(spec.episode_length, break_when_any_done=False)
        own = td.get("state_factors")
        factors = torch.zeros(*own.shape[:-1], len(names))
        for j, name in enumerate(env.factor_names):
            factors[..., names.index(name)] = own[..., j]
        data.append({"factors": factors, "action": td.get("action"), "reward": td.get(("next", "reward")),
                     "mist": list(env.mist_factors)})
    return names, data


def fit(data, task_ids, *, num_tasks: int, use_task: bool, mi_weight: float, updates: int, batch: int,
        window: int, seed: int) -> dict:
    """One fit of the structure objective on ``data`` (a list of per-task dicts); the gate per factor."""
    torch.manual_seed(seed)
    factors = torch.cat([d["factors"] for d in data])
    action = torch.cat([d["action"] for d in data])
    reward = torch.cat([d["reward"] for d in data])
    task = torch.cat([torch.nn.functional.one_hot(torch.full(d["reward"].shape[:2], t), num_tasks).float()
                      for d, t in zip(data, task_ids)])
    mean, std = factors.flatten(0, 1).mean(0), factors.flatten(0, 1).std(0).clamp_min(1e-6)
    latent = (factors - mean) / std
    dim = latent.shape[-1]
    structure = MistStructure(state_dim=dim, belief_dim=0, action_dim=action.shape[-1], cover="state",
                              task_dim=num_tasks if use_task else 0)
    loss_fn = MistStructureLoss(structure, mi_weight_end=mi_weight, use_task=use_task, total_steps=updates)
    opt = torch.optim.Adam(loss_fn.structure.parameters(), lr=1e-3)
    episodes, length = latent.shape[:2]
    mi = float("nan")
    for _ in range(updates):
        e = torch.randint(episodes, (batch,))
        t0 = torch.randint(length - window + 1, (batch,))
        idx = t0[:, None] + torch.arange(window)
        pick = (e[:, None], idx)
        td = TensorDict({"action": action[pick], "task": task[pick],
                         "next": {"state": latent[pick], "belief": latent[pick][..., :0], "reward": reward[pick]}},
                        batch_size=[batch, window])
        out = loss_fn(td)
        loss = out["loss_mist_sufficiency"] + out["loss_mist_mi"] + out["loss_mist_sparsity"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        mi = float(out["mist_mi_estimate"])
    with torch.no_grad():
        sample = latent.flatten(0, 1)[:4096]
        _, gate = structure.masked(sample, sample[..., :0])
    return {"kept": gate.float().mean(0).tolist(), "mi_estimate": mi}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", default="object", choices=sorted(SEQUENCES))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--episodes", type=int, default=64, help="random-policy episodes per task")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--window", type=int, default=32)
    parser.add_argument("--mi-weight", type=float, default=0.1, help="final MI weight (the recipe's mist.mi_weight)")
    args = parser.parse_args()
    # The fits read the masked latent directly; no actor is built over the structure (the loss warns of that).
    warnings.filterwarnings("ignore", message=".*no masked-features module")
    specs = sequence_specs(args.sequence)
    torch.manual_seed(0)  # the random policy's actions: the same data in every invocation
    names, data = rollouts(specs, episodes=args.episodes, seed=0)
    n = len(specs)
    mist_sets = {spec.name: d["mist"] for spec, d in zip(specs, data)}
    for condition in CONDITIONS:
        runs = []
        for seed in range(args.seeds):
            if condition == "own":
                runs.append([fit([d], [0], num_tasks=1, use_task=False, mi_weight=args.mi_weight, updates=args.updates,
                                 batch=args.batch, window=args.window, seed=seed) for d in data])
            else:
                runs.append([fit(data, list(range(n)), num_tasks=n, use_task=condition == "pooled_task",
                                 mi_weight=0.0 if condition == "pooled_no_mi" else args.mi_weight, updates=args.updates,
                                 batch=args.batch, window=args.window, seed=seed)])
        fits = list(zip(*runs))  # per task (own) or one pooled entry: the seeds' fits
        kept = {}
        for label, seeds_ in zip([s.name for s in specs] if condition == "own" else ["pooled"], fits):
            kept[label] = {name: round(sum(f["kept"][j] > 0.5 for f in seeds_) / len(seeds_), 2)
                           for j, name in enumerate(names)}
        print(json.dumps({"benchmark": "descriptor_mi", "sequence": args.sequence, "condition": condition,
                          "mi_weight": 0.0 if condition == "pooled_no_mi" else args.mi_weight,
                          "seeds": args.seeds, "updates": args.updates, "fraction_of_fits_keeping": kept,
                          "mist_factors": mist_sets,
                          "mi_estimate": [round(f["mi_estimate"], 3) for fs in fits for f in fs]}), flush=True)


if __name__ == "__main__":
    main()
