"""The probing table's world-model probes (paper Appendix "Full Results on Representation Probing",
``tab:representation``): with each method's exploration dataset (:func:`~mist_torchrl.exploration.phase.explore`)
at one env-step budget, train the same world model for the same number of updates (:func:`train_world_model`) and
probe its posterior for every ground-truth factor (:func:`probe_world_model`), plus what the data reached
(:func:`revealed_fraction`, :func:`coverage` over the :func:`controllable_factors`).

Probing: fresh rollouts under uniform random actions from random factor configurations (the env's own
reset draw, or every factor uniform on ``[-1, 1]``: the probing scaffolds ``probe_mass`` / ``probe_switch``
start their gate factor away from where the hidden factor shows, so only the second probes it), the trained world
model's posterior over each whole rollout (``[posterior class probabilities, belief]``, as
:func:`~mist_torchrl.evaluation.report.structure_report`), and :func:`~mist_torchrl.evaluation.probes.probe_r2` (two-layer MLP, 128
hidden, 40% of the episodes fitted, 60% held out).

This module is evaluation (R^2 probes of a trained world model), kept next to the explorers whose data it measures
until an ``evaluation/`` package exists to take it; it imports nothing of the other exploration modules but
:mod:`~mist_torchrl.exploration.collection` (and Curious Replay's adapter, for that method's training).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, ObservationNorm

from mist_torchrl import keys
from mist_torchrl.evaluation.probes import probe_r2
from mist_torchrl.exploration._checks import check_choice, check_int
from mist_torchrl.exploration.collection import ExplorationData, rollout_policy
from mist_torchrl.exploration.curious_replay import CuriousReplayAdapter
from mist_torchrl.policies.adaptation import WorldModelAdapter
from mist_torchrl.training.replay import replay_keys

__all__ = [
    "PROBE_INITS",
    "controllable_factors",
    "coverage",
    "observation_standardizer",
    "posterior_features",
    "probe_world_model",
    "revealed_fraction",
    "train_world_model",
    "uniform_factor_reset",
]


def controllable_factors(spec) -> tuple[str, ...]:
    """Factors an action reaches, directly or through other factors (a ``FactoredSpec``), in factor order."""
    reached = {f.name for f in spec.factors if f.action_parents}
    grew = True
    while grew:
        grew = False
        for f in spec.factors:
            if f.name not in reached and set(f.factor_parents) & reached:
                reached.add(f.name)
                grew = True
    return tuple(n for n in spec.factor_names if n in reached)


PROBE_INITS = ("env", "uniform")
"""Where probe episodes start: the env's own reset draw, or every factor uniform on ``[-1, 1]``."""


def uniform_factor_reset(num_envs: int, num_factors: int) -> TensorDict:
    """A reset tensordict setting every factor of every env uniformly on ``[-1, 1]`` (an intervention on all
    factors, through ``("intervention", ...)``), from the global RNG."""
    values = torch.rand(num_envs, num_factors) * 2 - 1
    mask = torch.ones(num_envs, num_factors, dtype=torch.bool)
    return TensorDict({(keys.INTERVENTION, "values"): values, (keys.INTERVENTION, "mask"): mask}, [num_envs])


def train_world_model(parts, data: ExplorationData, *, updates: int, batch_size: int, seq_len: int,
                      model_lr: float, device: torch.device | str = "cpu", progress=None,
                      curious_replay: dict | None = None) -> dict[str, float]:
    """``updates`` DreamerV3 world-model steps (model loss only: no actor, value or imagination) on every
    stored transition of ``data`` (:class:`~mist_torchrl.policies.adaptation.WorldModelAdapter`; with ``curious_replay``,
    a dict of its keyword arguments, Curious Replay's
    :class:`~mist_torchrl.exploration.curious_replay.CuriousReplayAdapter`)."""
    kwargs = {"batch_size": batch_size, "seq_len": seq_len, "size": data.frames + 1, "model_lr": model_lr,
              "device": device}
    adapter = (WorldModelAdapter(parts, **kwargs) if curious_replay is None
               else CuriousReplayAdapter(parts, **curious_replay, **kwargs))
    for batch in data.batches:
        adapter.extend(batch)
    chunk, done, metrics = max(updates // 20, 1), 0, {}
    while done < updates:
        step = min(chunk, updates - done)
        metrics = adapter.update(step)
        done += step
        if progress is not None:
            progress.update(step)
    return metrics


@torch.no_grad()
def posterior_features(parts, rollout: TensorDictBase, device: torch.device | str = "cpu") -> torch.Tensor:
    """``[N * T, state_dim + belief_dim]``: the world model's posterior over each whole rollout ``[N, T]``
    (posterior class probabilities of ``z`` and the belief ``h`` after each observation)."""
    n, t = rollout.shape[:2]
    present = set(rollout.keys(True))
    sample = rollout.select(*[k for k in replay_keys(parts.loss) if k in present])
    sample = sample.to(device)
    sample.update(parts.sample_template(n, t, device))
    out = parts.world_model(sample)
    belief = out.get(("next", keys.BELIEF))
    probs = parts.posterior_probs(out.get(("next", parts.obs_key)), belief)
    return torch.cat([probs, belief], -1).reshape(n * t, -1).cpu()


def probe_world_model(parts, env: EnvBase, *, steps: int, seed: int = 0, probe_steps: int = 1500,
                      init: str = "env", device: torch.device | str = "cpu", rounds: int = 1,
                      env_seed: int | None = None) -> dict[str, float]:
    """R^2 per factor of the trained world model on fresh random-action rollouts of ``env`` (each row one
    episode from a random factor configuration: the env's reset draw, ``init="env"``, or every factor
    uniform on ``[-1, 1]``, ``init="uniform"``, which reaches the states a scaffold's spec starts away
    from), plus ``"average"`` (their mean over the factors with an R^2: a factor constant on the held-out
    episodes has none). ``rounds``: roll ``env`` out that many times (``rounds x num_envs`` episodes from
    ``num_envs`` simulators, for simulators too heavy to hold one per episode). ``env_seed``: re-seed ``env``
    first, so every call probes the same episodes."""
    check_choice("init", init, PROBE_INITS)
    check_int("rounds", rounds)
    torch.manual_seed(seed)
    if env_seed is not None:
        env.set_seed(env_seed)
    base = getattr(env, "base_env", env)  # the factored POMDP under the suite's transforms
    if init == "uniform" and not hasattr(base, "reset_with"):
        raise ValueError(f"init='uniform' needs a factored POMDP (reset_with), got {type(base).__name__}")
    rollouts = []
    for _ in range(rounds):
        reset = uniform_factor_reset(env.batch_size[0], base.spec_.num_factors) if init == "uniform" else None
        rollouts.append(rollout_policy(env, None, steps, reset))
    rollout = rollouts[0] if rounds == 1 else torch.cat(rollouts, 0)
    features = posterior_features(parts, rollout, device)
    factors = rollout.get(("next", keys.STATE_FACTORS)).reshape(features.shape[0], -1)
    episode = torch.arange(rollout.shape[0]).unsqueeze(-1).expand(rollout.shape[:2]).reshape(-1)
    names = list(env.suite_info.factor_names)
    r2 = probe_r2(features, factors, names=names, seed=seed, groups=episode, steps=probe_steps)
    defined = [r2[n] for n in names if not math.isnan(r2[n])]  # nan: constant on the held-out episodes
    r2["average"] = sum(defined) / len(defined) if defined else float("nan")
    return r2


@torch.no_grad()
def revealed_fraction(env, data: ExplorationData) -> dict[str, float]:
    """Share of the env steps in ``data`` after which each hidden factor of the factored POMDP ``env`` showed
    in the observation (:meth:`~mist_torchrl.envs.FactoredPOMDPEnv.revealed` on the stored
    ``("next", "state_factors")`` and ``"action"``): whether a method's data performs the revealing actions.
    ``{}`` for a spec without hidden factors."""
    hidden = list(env.spec_.hidden_factors)
    if not hidden:
        return {}
    index = [env.factor_names.index(h) for h in hidden]
    shown = torch.zeros(len(hidden))
    for batch in data.batches:
        factors = batch.get(("next", keys.STATE_FACTORS))[..., :env.spec_.num_factors]
        shown += env.revealed(factors.to(env.device), batch.get(keys.ACTION).to(env.device))[..., index].reshape(
            -1, len(hidden)).sum(0).float().cpu()
    return {h: round(float(v) / max(data.frames, 1), 5) for h, v in zip(hidden, shown)}


@torch.no_grad()
def coverage(env: EnvBase, policy, factor_index: Sequence[int], *, steps: int) -> float:
    """Mean over ``factor_index`` of the standard deviation of the factor's values over every state a
    rollout of ``policy`` (``None``: uniform random actions) visits in ``env``: how far the states reach."""
    rollout = rollout_policy(env, policy, steps)
    values = rollout.get(("next", keys.STATE_FACTORS))[..., list(factor_index)].reshape(-1, len(factor_index))
    return float(values.std(0).mean())


@torch.no_grad()
def observation_standardizer(env: EnvBase, *, steps: int, min_scale: float = 1e-2) -> ObservationNorm:
    """TorchRL's ``ObservationNorm`` standardising ``"observation"`` per dimension with the mean and std of ``steps``
    uniform-random steps of ``env`` (every env row; the std floored at ``min_scale``, so a dimension that barely
    moves in those steps, a cube's quaternion before any rotation, is not blown up later). The probing table puts
    it on the RoboSuite scene, whose state mixes joint velocities (std about 10) with cube positions (about 0.08):
    under DreamerV3's symlog reconstruction alone the world model leaves the small ones out."""
    roll = rollout_policy(env, None, steps)
    obs = roll.get(("next", keys.OBSERVATION))
    obs = obs.reshape(-1, obs.shape[-1]).float()
    return ObservationNorm(loc=obs.mean(0), scale=obs.std(0).clamp_min(min_scale), in_keys=[keys.OBSERVATION],
                           standard_normal=True)
