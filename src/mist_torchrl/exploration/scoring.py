"""MIST's intervention scoring (paper Section 3.2, Eq. 5; the probing phase of Appendix D.2): candidate skills from
the prior are rolled out from interventions on the factors (:func:`intervention_segments`: one factor at ``V``
values, two rollouts per value; or :func:`paired_segments`: every factor at once, as the separability rounds), a
:class:`~mist_torchrl.exploration.SegmentEncoder` is trained on Eq. 5 over those segments, each candidate is scored
by its mean ``L_cl`` (lower = more informative, :func:`score_skills`), and :func:`mist_probing` collects the rest of
the phase with the best ``keep_skills`` of them. The scoring rollouts are env steps too: they count against the
budget and are stored in the dataset.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.envs import EnvBase

from mist_torchrl import keys
from mist_torchrl.exploration._checks import check_choice
from mist_torchrl.exploration.collection import ExplorationData, _store, collect, rollout_policy
from mist_torchrl.exploration.library import SkillLibrary
from mist_torchrl.exploration.separability import (
    SEGMENTS,
    SegmentEncoder,
    SegmentSeparabilityLoss,
    SeparabilityRewardTransform,
)
from mist_torchrl.exploration.skills import sample_skills

__all__ = [
    "SCORINGS",
    "SCORING_ENCODERS",
    "SCORING_SPLITS",
    "SEGMENT_AT",
    "heldout_envs_ok",
    "intervention_segments",
    "mist_probing",
    "paired_intervention_reset",
    "paired_reset",
    "paired_segments",
    "prior_skills",
    "resolve_scoring_encoder",
    "resolve_scoring_split",
    "score_skills",
    "scoring_frames",
]


SEGMENT_AT = ("start", "end")
"""Where :func:`intervention_segments` cuts the segment from each rollout."""

SCORINGS = ("per_factor", "joint")
"""How :func:`mist_probing` makes the candidates' segment sets: :func:`intervention_segments` (one set of
rollouts per skill and factor, one segment each) or :func:`paired_segments` (one set per skill, every factor
intervened at once, the segments of the window, as the separability rounds)."""

SCORING_ENCODERS = ("fresh", "library")
"""Which encoder scores the candidates: a fresh :class:`SegmentEncoder`, or the library's own (trained on its
separability rounds; ``separability_weight > 0``), each fine-tuned on the candidates' segments."""

SCORING_SPLITS = ("heldout", "in_sample")
"""Which segments score the candidates once the encoder has trained: ``heldout``, rollouts it did not train on
(two sets of paired rollouts at the same factor values, each fitted on and the other scored), or ``in_sample``, the
very segments it trained on (an encoder that memorises its few segments can score every candidate near Eq. 5's
floor, whatever the segments show of the factor)."""


def prior_skills(n: int, dim: int, seed: int) -> torch.Tensor:
    """``n`` candidate skills from ``Unif(S^{d-1})`` on a seeded stream."""
    return sample_skills(n, dim, torch.Generator().manual_seed(seed))


def paired_intervention_reset(num_envs: int, factor_names: Sequence[str], factors: Sequence[str], ranges: dict,
                              generator: torch.Generator | None = None) -> TensorDict:
    """A reset setting ``factors`` to ``V = num_envs / 2`` values drawn uniformly in their ``ranges``, the same in
    rows ``j`` and ``V + j`` (the pairs :class:`~mist_torchrl.exploration.SeparabilityRewardTransform` reads)."""
    if num_envs < 4 or num_envs % 2:
        raise ValueError(f"paired interventions need an even number of envs >= 4, got {num_envs}")
    v = num_envs // 2
    values = torch.zeros(num_envs, len(factor_names))
    mask = torch.zeros(num_envs, len(factor_names), dtype=torch.bool)
    for name in factors:
        low, high = ranges[name]
        j = list(factor_names).index(name)
        values[:, j] = (low + (high - low) * torch.rand(v, generator=generator)).repeat(2)
        mask[:, j] = True
    return TensorDict({(keys.INTERVENTION, "values"): values, (keys.INTERVENTION, "mask"): mask}, [num_envs])


def paired_reset(env: EnvBase, factors: Sequence[str], generator: torch.Generator | None = None, *,
                 num_envs: int | None = None) -> TensorDict:
    """The paired intervention reset of ``env`` (batched, even ``num_envs >= 4``: rows ``j`` and ``V + j`` share
    their values) that :func:`paired_segments` and the separability rounds roll out from: the factored POMDP's
    ``factors`` drawn in their ``init`` ranges (:func:`paired_intervention_reset`), or the base env's own
    ``paired_intervention(num_envs, generator)`` when it has one (the RoboSuite probing scene,
    :class:`~mist_torchrl.envs.robosuite.ProbeSceneEnv`: one variant per pair, among those that change
    ``factors``). ``num_envs``: a reset of that many rows (default: ``env``'s batch)."""
    base = getattr(env, "base_env", env)
    n = env.batch_size[0] if num_envs is None else num_envs
    if hasattr(base, "paired_intervention"):
        return base.paired_intervention(n, generator, factors=factors)
    if not hasattr(base, "spec_"):
        raise ValueError(f"{type(base).__name__} takes no interventions: paired resets need the factored POMDP "
                         "or the RoboSuite probing scene (env.batched=true)")
    spec = base.spec_
    return paired_intervention_reset(n, spec.factor_names, factors, {f.name: f.init for f in spec.factors}, generator)


def intervention_segments(env: EnvBase, policy, skill_env: Callable[[torch.Tensor], EnvBase], skills: torch.Tensor,
                          factors: Sequence[str], *, factor_names: Sequence[str], ranges: dict,
                          length: int, segment_length: int, segment_at: str = "start",
                          data: ExplorationData | None = None, keep: Sequence | None = None,
                          progress=None) -> TensorDict:
    """Eq. 5's segment sets for every (skill, factor): ``[C, F, 2V]`` anchors with their positives and
    negatives, under ``("segments", ...)``.

    For skill ``z`` and factor ``n``, the ``N = 2V`` envs of ``env`` reset with factor ``n`` at ``V`` evenly
    spaced values of its range (twice each: rows ``j`` and ``V + j``), the other factors drawn as usual, and
    roll ``length`` steps under ``z``. The segment is ``o_{t:t+k}`` (``k + 1`` observations), from the
    rollout's start (``segment_at="start"``, ``t = 0``) or its end (``"end"``, ``t = length - k``: what a skill
    shows only after it has acted for a while, such as a mass once the cube is lifted). Each row is an
    anchor; its positive is the other rollout at the same value, its negatives the other rollout's segments
    at the ``V - 1`` other values. The rollouts are appended to ``data`` (each row one trajectory).
    """
    n = env.batch_size[0]
    check_choice("segment_at", segment_at, SEGMENT_AT)
    if n < 4 or n % 2:
        raise ValueError(f"intervention segments need an even number of envs >= 4, got {n}")
    v = n // 2
    other = torch.tensor([[j for j in range(v) if j != i] for i in range(v)])  # [V, V-1]
    anchors, positives, negatives = [], [], []
    for z in skills:
        tenv = skill_env(z.unsqueeze(0))
        per_factor = ([], [], [])
        for name in factors:
            low, high = ranges[name]
            values = low + (high - low) * (torch.arange(v, dtype=torch.float32) + 0.5) / v
            column = torch.zeros(n, len(factor_names))
            column[:, list(factor_names).index(name)] = values.repeat(2)
            mask = torch.zeros(n, len(factor_names), dtype=torch.bool)
            mask[:, list(factor_names).index(name)] = True
            reset = TensorDict({(keys.INTERVENTION, "values"): column, (keys.INTERVENTION, "mask"): mask}, [n])
            roll = rollout_policy(tenv, policy, length, reset)
            obs = torch.cat([roll[keys.OBSERVATION][:, :1], roll["next", keys.OBSERVATION]], 1)
            obs = obs[:, :segment_length + 1] if segment_at == "start" else obs[:, -(segment_length + 1):]
            first, second = obs[:v], obs[v:]
            per_factor[0].append(torch.cat([first, second]))
            per_factor[1].append(torch.cat([second, first]))
            per_factor[2].append(torch.cat([second[other], first[other]]))
            _store(data, roll, keep, progress)
        for out, part in zip((anchors, positives, negatives), per_factor):
            out.append(torch.stack(part))
    c, f = len(skills), len(factors)
    return TensorDict({(SEGMENTS, "anchor"): torch.stack(anchors), (SEGMENTS, "positive"): torch.stack(positives),
                       (SEGMENTS, "negatives"): torch.stack(negatives)}, [c, f, n])


def _fit_encoder(loss: SegmentSeparabilityLoss, optimizer: torch.optim.Optimizer, segments: TensorDict,
                 updates: int) -> TensorDictBase | None:
    flat, out = segments.reshape(-1), None
    for _ in range(updates):
        out = loss(flat)
        optimizer.zero_grad(set_to_none=True)
        out["loss_separability"].backward()
        optimizer.step()
    return out


def score_skills(segments: TensorDict, *, encoder_dim: int = 32, hidden: int = 256, updates: int = 200,
                 lr: float = 1e-3, seed: int = 0, encoder: nn.Module | None = None,
                 optimizer: torch.optim.Optimizer | None = None,
                 split: str = "in_sample") -> tuple[torch.Tensor, dict[str, float]]:
    """Train a :class:`SegmentEncoder` on every segment set (Eq. 5, ``tau = 1``), then score each skill by its
    mean per-anchor ``L_cl`` over the other dimensions (factors or segment windows, and anchors): ``[C]``,
    lower = more informative. ``encoder`` (with its ``optimizer``): fine-tune that encoder (e.g. the one a
    :class:`~.library.SkillLibrary` trained on its separability rounds) instead of a fresh one.

    ``split`` (:data:`SCORING_SPLITS`): ``"in_sample"`` scores the segments the encoder trained on. ``"heldout"``
    takes ``segments`` as ``[C, 2, ...]``: two sets of rollouts at the same factor values (as
    :func:`paired_segments` makes them with ``heldout=True``); an encoder trains on one set and scores the other,
    both ways, and each candidate's score is the mean of the two. Each held-out encoder starts from a copy of
    ``encoder`` with a fresh Adam of ``lr`` (``encoder`` itself is left as it was), or from the same fresh one."""
    check_choice("split", split, SCORING_SPLITS)
    if split == "heldout" and (segments.ndim < 3 or segments.shape[1] != 2):
        raise ValueError(f"split='heldout' takes segments [C, 2, ..., 2V] (two rollout sets at the same values), "
                         f"got batch size {tuple(segments.shape)}")
    anchor = segments.get((SEGMENTS, "anchor"))
    k, d = anchor.shape[-2:]

    def fresh() -> nn.Module:
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            return SegmentEncoder(d, k, encoder_dim, hidden=hidden)

    if split == "in_sample":
        encoder = fresh() if encoder is None else encoder
        segments = segments.to(next(encoder.parameters()).device)
        loss = SegmentSeparabilityLoss(encoder)
        out = _fit_encoder(loss, optimizer or torch.optim.Adam(encoder.parameters(), lr=lr), segments, updates)
        scores = loss.scores(segments).mean((-1, -2))  # [C]
        accuracy = float(out["separability_accuracy"]) if out is not None else float("nan")
    else:
        scores, accuracies = 0.0, []
        for fit, held in ((0, 1), (1, 0)):
            fold_encoder = fresh() if encoder is None else copy.deepcopy(encoder)
            device = next(fold_encoder.parameters()).device
            loss = SegmentSeparabilityLoss(fold_encoder)
            _fit_encoder(loss, torch.optim.Adam(fold_encoder.parameters(), lr=lr), segments[:, fit].to(device),
                         updates)
            held_out = segments[:, held].to(device)
            scores = scores + loss.scores(held_out).mean((-1, -2)) / 2
            with torch.no_grad():
                accuracies.append(float(loss(held_out.reshape(-1))["separability_accuracy"]))
        accuracy = sum(accuracies) / 2
    stats = {"separability_loss": float(scores.mean()), "separability_accuracy": accuracy,
             "infonce_identical": math.log(1 + segments.get((SEGMENTS, "negatives")).shape[-3])}
    return scores.cpu(), stats


def paired_segments(env: EnvBase, policy, skill_env: Callable[[torch.Tensor], EnvBase], skills: torch.Tensor,
                    factors: Sequence[str], *, length: int,
                    transform: SeparabilityRewardTransform, generator: torch.Generator | None = None,
                    factor_names: Sequence[str] | None = None, ranges: dict | None = None,
                    data: ExplorationData | None = None, keep: Sequence | None = None, heldout: bool = False,
                    progress=None) -> TensorDict:
    """Eq. 5's segment sets for every skill from one set of paired rollouts each, as the separability rounds
    make them: ``[C, W, 2V]`` anchors / positives / negatives under ``("segments", ...)``.

    For skill ``z``, the ``2V`` envs of ``env`` reset with every factor of ``factors`` at ``V`` values drawn in
    its range (:func:`paired_reset`, or :func:`paired_intervention_reset` over ``factor_names`` and ``ranges``
    when given: rows ``j`` and ``V + j`` share them) and roll ``length`` steps
    under ``z``; ``transform`` (a :class:`~mist_torchrl.exploration.SeparabilityRewardTransform`, its
    ``segment_length`` and ``window``) cuts the ``W`` segments and pairs them. ``C x 2V x length`` env steps,
    whatever the number of factors; the rollouts are appended to ``data`` (each row one trajectory).

    ``heldout=True`` (``num_envs`` a multiple of 4, at least 8): the first and the second half of the envs get the
    same paired reset of ``V = num_envs / 4`` values, so each skill has two rollout sets at the same values:
    ``[C, 2, W, 2V]`` (for :func:`score_skills` with ``split="heldout"``)."""
    n = env.batch_size[0]
    if heldout and not heldout_envs_ok(n):
        raise ValueError(f"heldout paired segments need a multiple of 4 envs, at least 8 (two paired sets of "
                         f">= 2 values), got {n}")
    rows = n // 2 if heldout else n
    sets = []
    for z in skills:
        reset = (paired_reset(env, factors, generator, num_envs=rows) if ranges is None
                 else paired_intervention_reset(rows, factor_names, factors, ranges, generator))
        if heldout:
            reset = torch.cat([reset, reset])
        roll = rollout_policy(skill_env(z.unsqueeze(0)), policy, length, reset)
        cut = (torch.stack([transform.segments(roll[:rows]), transform.segments(roll[rows:])]) if heldout
               else transform.segments(roll))
        sets.append(cut.cpu())
        _store(data, roll, keep, progress)
    return torch.stack(sets)


def scoring_frames(scoring: str, *, candidates: int, factors: int, num_envs: int, rollout_length: int) -> int:
    """Env steps of mist's scoring rollouts."""
    check_choice("scoring", scoring, SCORINGS)
    return candidates * (factors if scoring == "per_factor" else 1) * num_envs * rollout_length


def heldout_envs_ok(num_envs: int) -> bool:
    """Whether ``num_envs`` envs can roll out held-out scoring's two paired sets at the same values (each of
    ``num_envs / 4 >= 2`` values): a multiple of 4, at least 8."""
    return num_envs >= 8 and num_envs % 4 == 0


def resolve_scoring_split(scoring_split: str, *, scoring: str, num_envs: int) -> str:
    """mist's ``scoring_split`` with ``"auto"`` resolved: ``"heldout"`` where it can run (``scoring="joint"`` and
    ``num_envs`` a multiple of 4, at least 8: two paired rollout sets of ``num_envs / 4`` values), else
    ``"in_sample"``; an explicit choice is returned as it is."""
    check_choice("scoring_split", scoring_split, ("auto", *SCORING_SPLITS))
    check_choice("scoring", scoring, SCORINGS)
    if scoring_split != "auto":
        return scoring_split
    return "heldout" if scoring == "joint" and heldout_envs_ok(num_envs) else "in_sample"


def resolve_scoring_encoder(scoring_encoder: str, *, scoring: str, separability_weight: float) -> str:
    """mist's ``scoring_encoder`` with ``"auto"`` resolved: ``"library"`` (the library's own encoder) when the
    library has one (``separability_weight > 0``) and the scoring cuts its segments (``scoring="joint"``),
    else ``"fresh"``."""
    check_choice("scoring_encoder", scoring_encoder, ("auto", *SCORING_ENCODERS))
    check_choice("scoring", scoring, SCORINGS)
    if scoring_encoder != "auto":
        return scoring_encoder
    return "library" if separability_weight > 0 and scoring == "joint" else "fresh"


def mist_probing(library: SkillLibrary, env: EnvBase, frames: int, *, data: ExplorationData, candidates: int,
                 factors: Sequence[str], rollout_length: int, segment_length: int, segment_at: str = "end",
                 keep_skills: int = 1, encoder_dim: int = 32, encoder_hidden: int = 256, encoder_updates: int = 200,
                 encoder_lr: float = 1e-3, seed: int = 0, frames_per_batch: int, keep: Sequence | None = None,
                 scoring: str = "per_factor", scoring_encoder: str = "fresh", segment_window: int | None = None,
                 scoring_split: str = "in_sample", progress=None) -> dict:
    """MIST's probing phase on a trained skill ``library`` (``env``: the factored POMDP, batched, even
    ``num_envs >= 4``; or the RoboSuite probing scene with ``scoring="joint"``): ``candidates`` skills from the
    prior, rolled out from interventions on ``factors``
    (``scoring="per_factor"``: :func:`intervention_segments`, one segment at ``segment_at``; ``"joint"``:
    :func:`paired_segments`, the segments of the last ``segment_window`` steps; stored in ``data``), scored
    by segment separability (:func:`score_skills`; ``scoring_encoder="library"``: the library's own encoder,
    fine-tuned; ``scoring_split``: on the segments the encoder trained on, or on held-out rollout pairs), then
    ``frames`` more env steps under the best ``keep_skills`` of them (stored in ``data``).

    Returns ``{"skills": [keep_skills, d_z], "scores": [candidates], "order": [candidates] (best first),
    "separability": {...}, "scoring_batches": the batches of ``data`` the scoring rollouts added}``."""
    check_choice("scoring", scoring, SCORINGS)
    check_choice("scoring_encoder", scoring_encoder, SCORING_ENCODERS)
    check_choice("scoring_split", scoring_split, SCORING_SPLITS)
    if scoring_split == "heldout" and (scoring != "joint" or not heldout_envs_ok(env.batch_size[0])):
        raise ValueError(f"scoring_split='heldout' needs scoring='joint' and a multiple of 4 envs, at least 8 (two "
                         f"paired rollout sets at the same values), got scoring={scoring!r} with "
                         f"{env.batch_size[0]} envs; use scoring_split='in_sample'")
    if scoring_encoder == "library" and library.separability_weight <= 0:
        raise ValueError("scoring_encoder='library' needs a library with separability_weight > 0 (its encoder)")
    pool = prior_skills(candidates, library.skill_dim, seed)
    before = len(data.batches)
    skill_env = lambda z: library.make_env(env, z)
    if scoring == "per_factor":
        base = getattr(env, "base_env", env)
        if not hasattr(base, "spec_"):
            raise ValueError(f"scoring='per_factor' intervenes on one factored-POMDP factor at a time; "
                             f"{type(base).__name__} has no factor ranges: use scoring='joint'")
        names, ranges = list(base.spec_.factor_names), {f.name: f.init for f in base.spec_.factors}
        segments = intervention_segments(
            env, library.actor, skill_env, pool, factors, factor_names=names, ranges=ranges, length=rollout_length,
            segment_length=segment_length, segment_at=segment_at, data=data, keep=keep, progress=progress)
    else:
        transform = (library.separability_reward if scoring_encoder == "library" else
                     SeparabilityRewardTransform(nn.Identity(), segment_length, window=segment_window))
        if scoring_encoder == "library" and (transform.segment_length, transform.window) != (segment_length,
                                                                                              segment_window):
            raise ValueError(f"the library cuts segments of {transform.segment_length} steps in a window of "
                             f"{transform.window}, not segment_length={segment_length}, "
                             f"segment_window={segment_window}")
        segments = paired_segments(env, library.actor, skill_env, pool, factors, length=rollout_length,
                                   transform=transform,
                                   generator=torch.Generator().manual_seed(seed + 1), data=data, keep=keep,
                                   heldout=scoring_split == "heldout", progress=progress)
    scored = len(data.batches) - before
    own = {"encoder": library.encoder, "optimizer": library.encoder_optimizer} if scoring_encoder == "library" else {}
    scores, sep = score_skills(segments, encoder_dim=encoder_dim, hidden=encoder_hidden, updates=encoder_updates,
                               lr=encoder_lr, seed=seed, split=scoring_split, **own)
    order = torch.argsort(scores)
    skills = pool[order[:keep_skills]]
    collect(library.make_env(env, skills), library.actor, frames, frames_per_batch=frames_per_batch, data=data,
            keep=keep, progress=progress)
    return {"skills": skills, "scores": scores, "order": order, "separability": sep, "scoring_batches": scored}
