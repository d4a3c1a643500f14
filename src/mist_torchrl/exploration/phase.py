"""The exploration phase: :func:`explore` spends an env-step budget with one method of :data:`METHODS` (the
probing table's collection, and ``mist_dreamer.py``'s probing phase before DreamerV3's own), and the budgeting of
its parts: mist's split of the steps (:func:`mist_phase_frames`), the skill library's training phase with or
without separability rounds (:func:`library_phase`) and the lengths of the intervention rollouts
(:func:`resolve_mist_lengths`, from the factors' :func:`reveal_horizon`).

Methods (``METHODS``):

* ``random``: uniform random actions.
* ``diayn`` / ``metra``: a skill-conditioned policy ``pi(a | o, z)`` trained with TorchRL's ``SACLoss`` on
  the method's intrinsic reward (:class:`~mist_torchrl.exploration.DIAYNRewardTransform`,
  :class:`~mist_torchrl.exploration.METRARewardTransform`, relabelled with the current networks at
  every update); every env step it takes is in the dataset.
* ``plan2explore``: a policy ``pi(a | o)`` trained with TorchRL's ``SACLoss`` (the same code as the skill
  libraries, :class:`~mist_torchrl.exploration.library.DisagreementExplorer`) on the disagreement of an ensemble of
  one-step heads ``[o_t, a_t] -> o_{t+1}`` (:class:`~mist_torchrl.exploration.ensemble.EnsembleMLP`, fitted on the
  same batches); every env step it takes is in the dataset.
* ``curious_replay``: random actions as ``random``; the world model trains from TorchRL's prioritised
  sequence sampler with each sampled sequence's model loss as its priority
  (:class:`~mist_torchrl.exploration.curious_replay.CuriousReplayAdapter`).
* ``mist``: the METRA (or DIAYN) library trained on the first ``1 - probing_fraction`` of the budget (the
  very data of that method's first part), then the probing phase (paper: 10% of the env steps,
  :func:`~mist_torchrl.exploration.scoring.mist_probing`): candidate skills are rolled out from interventions
  (``reset_with``: one factor set to ``V`` values, two rollouts per value), a
  :class:`~mist_torchrl.exploration.SegmentEncoder` is trained on Eq. 5 over those segments, each candidate is
  scored by its mean ``L_cl`` over the factors (lower = more informative), and the rest of the phase is collected
  with the best ``keep`` skills. The scoring rollouts are env steps too: they count against the budget and are
  stored in the dataset.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl.envs import EnvBase

from mist_torchrl.exploration._checks import check_choice, check_int
from mist_torchrl.exploration.collection import ExplorationData, _store, collect, rollout_policy
from mist_torchrl.exploration.library import SkillLibrary
from mist_torchrl.exploration.scoring import mist_probing, paired_reset, scoring_frames
from mist_torchrl.exploration.skills import sample_skills

__all__ = [
    "METHODS",
    "choose_factors",
    "explore",
    "library_phase",
    "mist_phase_frames",
    "resolve_mist_lengths",
    "reveal_horizon",
    "separability_lengths",
    "separability_library_phase",
]


METHODS = ("random", "diayn", "metra", "mist", "plan2explore", "curious_replay")
"""Methods of the probing table."""


def choose_factors(choice, spec) -> list[str]:
    """mist's ``factors`` setting as a list: ``"all"`` (every factor of ``spec``), ``"hidden"`` (its hidden ones,
    what a probing scaffold is built to show) or the given names; ``spec`` has ``factor_names`` and
    ``hidden_factors`` (a factored spec, or the probing recipe's description of the RoboSuite scene)."""
    if choice == "all":
        return list(spec.factor_names)
    if choice == "hidden":
        return list(spec.hidden_factors)
    return list(choice)


def reveal_horizon(env, factors: Sequence[str]) -> int | None:
    """Fewest steps after which every hidden factor of ``factors`` has shown in the observation of the
    factored POMDP ``env`` (a :class:`~mist_torchrl.envs.FactoredPOMDPEnv`): for each such factor, the noise-free
    dynamics (:meth:`~mist_torchrl.envs.FactoredPOMDPEnv.transition_mean`) from the middle of every factor's
    ``init`` range under each constant corner action in ``{-1, 1}^A``, the first step it is
    :meth:`~mist_torchrl.envs.FactoredPOMDPEnv.revealed`, the best action's; then the largest over factors.
    0 when none of ``factors`` is hidden; ``None`` when one does not show within an episode that way."""
    spec = env.spec_
    hidden = [f for f in factors if f in spec.hidden_factors]
    if not hidden:
        return 0
    if spec.action_dim > 12:
        raise ValueError(f"reveal_horizon tries 2^A constant actions; A={spec.action_dim} is too many")
    corners = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0])] * spec.action_dim).reshape(-1, spec.action_dim)
    start = torch.tensor([(f.init[0] + f.init[1]) / 2 for f in spec.factors], device=env.device)
    corners = corners.to(env.device)
    index = [spec.index(f) for f in hidden]
    x = start.expand(corners.shape[0], -1).clone()
    first = torch.full((corners.shape[0], len(index)), -1, dtype=torch.long)
    for t in range(1, spec.episode_length + 1):
        x = env.transition_mean(x, corners)
        shown = env.revealed(x, corners)[:, index].cpu()
        first = torch.where((first < 0) & shown, torch.full_like(first, t), first)
        if (first >= 0).any(0).all():
            break
    if not (first >= 0).any(0).all():
        return None
    return int(torch.where(first >= 0, first, spec.episode_length + 1).min(0).values.max())


def separability_lengths(horizon: int | None, *, episode_length: int, segment_length: int) -> dict[str, int]:
    """Default lengths of the paired intervention rollouts from a :func:`reveal_horizon` ``h``: ``rollout_length =
    min(episode_length, 2 h + k)`` (a skill at half the fastest speed still shows the factor before the end) and
    ``segment_window`` = the whole segments after ``h`` (``rollout_length - h``, down to a multiple of ``k``, at
    least ``k``: what a skill can show once it has reached the factor). ``h = None`` (never shows that way):
    the whole episode and every segment of it."""
    k = check_int("segment_length", segment_length)
    if horizon is None:
        length = episode_length
        return {"rollout_length": length, "segment_window": length // k * k}
    length = max(min(episode_length, 2 * horizon + k), k)
    window = max((length - horizon) // k * k, k)
    return {"rollout_length": length, "segment_window": window}


def resolve_mist_lengths(env, *, factors: Sequence[str], segment_length: int, rollout_length: int | str = "auto",
                         segment_window: int | str | None = "auto",
                         episode_length: int | None = None) -> dict[str, int | None]:
    """mist's ``rollout_length`` and ``segment_window`` with ``"auto"`` resolved on the factored POMDP ``env`` (a
    :class:`~mist_torchrl.envs.FactoredPOMDPEnv`, or an env wrapping one as ``base_env``): from the
    :func:`reveal_horizon` ``h`` of ``factors`` through :func:`separability_lengths`; with an explicit
    ``rollout_length``, ``segment_window="auto"`` is ``rollout_length - h`` down to a multiple of ``segment_length``
    (at least one segment). ``segment_window=None`` is the whole rollout. ``env=None`` (or an env without a
    factored spec, such as the RoboSuite probing scene): no noise-free model gives ``h``, so ``auto`` is the whole
    episode of ``episode_length`` steps (``h = None``).

    Returns ``{"rollout_length", "segment_window", "reveal_horizon"}``."""
    base = getattr(env, "base_env", env)
    k = check_int("segment_length", segment_length)
    if base is None or not hasattr(base, "spec_"):
        if episode_length is None:
            raise ValueError("resolve_mist_lengths needs episode_length for an env without a factored spec")
        horizon = None
    else:
        horizon, episode_length = reveal_horizon(base, factors), base.spec_.episode_length
    auto = separability_lengths(horizon, episode_length=episode_length, segment_length=k)
    length = auto["rollout_length"] if rollout_length == "auto" else check_int("rollout_length", rollout_length)
    if segment_window == "auto":
        window = auto["segment_window"] if rollout_length == "auto" else max((length - (horizon or 0)) // k * k, k)
    else:
        window = None if segment_window is None else check_int("segment_window", segment_window)
    return {"rollout_length": length, "segment_window": window, "reveal_horizon": horizon}


def mist_phase_frames(frames: int, *, frames_per_batch: int, probing_fraction: float, scoring: int) -> dict[str, int]:
    """Env steps of mist's parts out of ``frames``: ``library`` (skill training: ``1 - probing_fraction`` of
    them, in whole batches of ``frames_per_batch``), ``scoring`` (the intervention rollouts) and ``probing``
    (the kept skills: the rest, negative when the scoring rollouts do not fit)."""
    library = int((1.0 - probing_fraction) * frames) // frames_per_batch * frames_per_batch
    return {"library": library, "scoring": scoring, "probing": frames - library - scoring}


def library_phase(library: SkillLibrary, env: EnvBase, frames: int, *, data: ExplorationData,
                  frames_per_batch: int, factors: Sequence[str] = (), rollout_length: int = 48, seed: int = 0,
                  keep: Sequence | None = None, progress=None) -> dict:
    """``frames`` env steps of the skill ``library`` acting and training on ``env``: plain collection with
    ``separability_weight = 0`` (today's METRA / DIAYN), else :func:`separability_library_phase` over
    ``factors``. Returns the separability stats (``{}`` without)."""
    if library.separability_weight <= 0:
        collect(library.make_env(env), library.actor, frames, frames_per_batch=frames_per_batch, data=data,
                on_batch=library.train_on, keep=keep, progress=progress)
        return {}
    if not factors:
        raise ValueError("separability_weight > 0 needs the factors to intervene on")
    return separability_library_phase(library, env, frames, data=data, factors=factors,
                                      rollout_length=rollout_length, frames_per_batch=frames_per_batch, seed=seed,
                                      keep=keep, progress=progress)


def separability_library_phase(library: SkillLibrary, env: EnvBase, frames: int, *, data: ExplorationData,
                               factors: Sequence[str], rollout_length: int, frames_per_batch: int,
                               batches_per_round: int = 4, seed: int = 0, keep: Sequence | None = None,
                               progress=None) -> dict:
    """The skill library's training phase with segment separability in its reward (``library.separability_weight
    > 0``): ``frames`` env steps of ``env`` (the factored POMDP or the RoboSuite probing scene, batched, even
    ``num_envs >= 4``) alternating
    ``batches_per_round`` collector batches from the skill prior (SAC on the skill reward) with one round of
    paired intervention rollouts (``rollout_length`` steps of every env under one prior skill, ``factors``
    jointly set by :func:`~.scoring.paired_reset`), which :meth:`~.library.SkillLibrary.train_separability` scores and
    trains on. Every step is stored in ``data``; the steps that do not fill a round go to a last collection.

    Returns ``{"rounds", "round_frames", "separability_reward_first" / "_last" (per segment set, summed over a
    rollout), "separability_accuracy_last"}``."""
    n = env.batch_size[0]
    round_frames, chunk = n * rollout_length, batches_per_round * frames_per_batch
    rounds = frames // (chunk + round_frames)
    generator = torch.Generator().manual_seed(seed)
    skills = sample_skills(max(rounds, 1), library.skill_dim, generator)
    for i in range(rounds):
        collect(library.make_env(env), library.actor, chunk, frames_per_batch=frames_per_batch, data=data,
                on_batch=library.train_on, keep=keep, progress=progress)
        reset = paired_reset(env, factors, generator)
        roll = rollout_policy(library.make_env(env, skills[i:i + 1]), library.actor, rollout_length, reset)
        _store(data, roll, keep, progress)  # numbers the rollout's trajectories (a latent world model trains on it)
        library.train_separability(roll.clone())
    collect(library.make_env(env), library.actor, frames - rounds * (chunk + round_frames),
            frames_per_batch=frames_per_batch, data=data, on_batch=library.train_on, keep=keep, progress=progress)
    h = library.history
    return {"rounds": rounds, "round_frames": rounds * round_frames,
            "separability_reward_first": h["separability_reward"][0] if rounds else None,
            "separability_reward_last": h["separability_reward"][-1] if rounds else None,
            "separability_accuracy_last": h["separability_accuracy"][-1] if rounds else None}


def explore(method: str, env: EnvBase, frames: int, *, frames_per_batch: int, library: SkillLibrary | None = None,
            mist: dict | None = None, keep: Sequence | None = None, seed: int = 0,
            progress=None) -> tuple[ExplorationData, dict]:
    """``frames`` env steps of ``env`` collected by one exploration ``method`` of :data:`METHODS` (a probing
    phase): ``random`` / ``curious_replay``: uniform random actions (Curious Replay acts on the world model's
    replay, not on collection); ``diayn`` / ``metra`` / ``plan2explore``: ``library`` (a :class:`~.library.SkillLibrary`
    or :class:`~.library.DisagreementExplorer`) acts and trains after every batch; ``mist``: the skill ``library``
    trains on the first ``1 - mist["probing_fraction"]`` of the steps, then :func:`~.scoring.mist_probing` (``mist``:
    its keyword arguments, ``scoring`` steps = ``candidates x factors x num_envs x rollout_length``) spends
    the rest.

    Returns the batches (``[num_envs, time]``, only the ``keep`` keys, trajectory ids distinct across parts)
    and a stats dict."""
    check_choice("method", method, METHODS)
    data, stats = ExplorationData(), {"method": method}
    if method in ("random", "curious_replay"):
        collect(env, None, frames, frames_per_batch=frames_per_batch, data=data, keep=keep, progress=progress)
    elif method != "mist":
        if library is None:
            raise ValueError(f"method={method!r} needs its library (SkillLibrary or DisagreementExplorer)")
        collect(library.make_env(env), library.actor, frames, frames_per_batch=frames_per_batch, data=data,
                on_batch=library.train_on, keep=keep, progress=progress)
        stats["updates"] = library.updates
    else:
        if library is None or mist is None:
            raise ValueError("method='mist' needs a skill library and the mist keyword arguments")
        mist = dict(mist)
        fraction = mist.pop("probing_fraction")
        n = env.batch_size[0]
        scoring = scoring_frames(mist.get("scoring", "per_factor"), candidates=mist["candidates"],
                                 factors=len(mist["factors"]), num_envs=n, rollout_length=mist["rollout_length"])
        split = mist_phase_frames(frames, frames_per_batch=frames_per_batch, probing_fraction=fraction,
                                  scoring=scoring)
        if split["library"] <= 0 or split["probing"] < 0:
            raise ValueError(f"mist cannot split {frames} env steps: {split} (library > 0, probing >= 0)")
        sep = library_phase(library, env, split["library"], data=data, frames_per_batch=frames_per_batch,
                            factors=mist["factors"], rollout_length=mist["rollout_length"], seed=seed, keep=keep,
                            progress=progress)
        stats.update({f"library_{k}": v for k, v in sep.items()})
        phase = mist_probing(library, env, split["probing"], data=data, seed=seed, frames_per_batch=frames_per_batch,
                             keep=keep, progress=progress, **mist)
        stats.update(split, updates=library.updates, candidate_scores=[round(float(x), 4) for x in phase["scores"]],
                     kept=[int(i) for i in phase["order"][:len(phase["skills"])]], **phase["separability"])
    if data.frames != frames:
        raise RuntimeError(f"{method} collected {data.frames} env steps, not {frames}")
    if library is not None and library.history["intrinsic_reward"]:
        rewards = library.history["intrinsic_reward"]
        stats["intrinsic_reward_last"] = rewards[-1]
    return data, stats
