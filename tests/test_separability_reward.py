"""Segment separability as the exploration policy's reward: SeparabilityRewardTransform, the skill library's
separability rounds (mist_torchrl.exploration.phase.separability_library_phase)."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv

from mist_torchrl import exploration
from mist_torchrl.envs import FactoredPOMDPEnv
from mist_torchrl.exploration import (
    SEPARABILITY_REWARD,
    SegmentEncoder,
    SegmentSeparabilityLoss,
    SeparabilityRewardTransform,
)


def _rollouts(obs):
    return TensorDict({"observation": obs[:, :-1], ("next", "observation"): obs[:, 1:]}, obs.shape[:1] + (obs.shape[1] - 1,))


def test_reward_is_zero_for_identical_segments_and_positive_for_separating_ones():
    torch.manual_seed(0)
    v, t, d, k = 4, 12, 6, 4
    transform = SeparabilityRewardTransform(SegmentEncoder(d, k + 1, 16, hidden=32), k)
    same = _rollouts(torch.randn(1, t + 1, d).expand(2 * v, t + 1, d).clone())
    reward = transform(same)["next", SEPARABILITY_REWARD]
    assert reward.shape == (2 * v, t, 1) and reward.abs().max() < 1e-5
    values = torch.randn(v, 1, d).repeat(2, 1, 1)  # rows j and V + j share a value, which shows in every step
    separating = _rollouts(values.expand(2 * v, t + 1, d) + 0.01 * torch.randn(2 * v, t + 1, d))
    reward = transform(separating)["next", SEPARABILITY_REWARD][..., 0]
    assert (reward > 0).all()
    # each segment's score is spread over its k steps: a rollout's sum is the sum of its segments' log-ratios
    assert torch.allclose(reward.sum(1), transform.segment_scores(separating).sum(1), atol=1e-5)
    assert (transform.segment_scores(separating) <= math.log(1 + (v - 1)) - math.log(1 + (v - 1) * math.exp(-2)) + 1e-5).all()


def test_segments_pair_rows_and_leave_steps_past_the_last_segment_unrewarded():
    torch.manual_seed(0)
    obs = torch.randn(4, 8, 3)  # 7 steps, k = 3: two segments, step 6 has none
    transform = SeparabilityRewardTransform(SegmentEncoder(3, 4, 8, hidden=16), 3)
    rollouts = _rollouts(obs)
    seg = transform.segments(rollouts)
    assert seg.batch_size == (2, 4)
    assert torch.equal(seg["segments", "anchor"][1, 0], obs[0, 3:7])
    assert torch.equal(seg["segments", "positive"][1, 0], obs[2, 3:7])  # row 0's pair is row V + 0 = 2
    assert torch.equal(seg["segments", "negatives"][0, 0, 0], obs[3, 0:4])  # the other half at the other value
    assert torch.equal(seg["segments", "negatives"][0, 3, 0], obs[0, 0:4])
    reward = transform(rollouts)["next", SEPARABILITY_REWARD]
    assert (reward[:, 6] == 0).all() and (reward[:, :6] != 0).all()
    with pytest.raises(ValueError, match="even number"):
        transform(_rollouts(torch.randn(3, 8, 3)))
    with pytest.raises(RuntimeError, match="whole sets"):
        TransformedEnv(FactoredPOMDPEnv("default", num_envs=4), transform).rollout(2)


def _lift_policy(lift: bool):
    def policy(td):
        action = torch.zeros(*td.batch_size, 2)
        action[..., 1] = -1.0 if lift else 1.0  # probe_mass's fixed map: action:1 = -1 raises lift, +1 keeps it low
        td.set("action", action)
        return td
    return policy


def test_a_policy_that_reveals_the_factor_earns_more_than_one_that_does_not():
    """probe_mass: masses show only once the arm is lifted. Paired interventions on both masses; an encoder
    trained on both policies' segments scores the lifting policy's segments above the idle policy's."""
    torch.manual_seed(0)
    env = TransformedEnv(FactoredPOMDPEnv("probe_mass", num_envs=8, seed=0), InitTracker())
    names = list(env.base_env.factor_names)
    ranges = {"mass_a": (-1.0, 1.0), "mass_b": (-1.0, 1.0)}
    generator = torch.Generator().manual_seed(0)
    k = 8
    SETS = 12

    def rollouts(lift):
        reset = exploration.paired_intervention_reset(8, names, ["mass_a", "mass_b"], ranges, generator)
        return exploration.rollout_policy(env, _lift_policy(lift), 96, reset)  # lifted from about step 45

    encoder = SegmentEncoder(32, k + 1, 32, hidden=64)
    transform, loss = SeparabilityRewardTransform(encoder, k), SegmentSeparabilityLoss(encoder)
    optimizer = torch.optim.Adam(encoder.parameters(), lr=1e-3)
    train = torch.cat([transform.segments(rollouts(lift)).reshape(-1) for lift in (True, False) for _ in range(SETS)])
    for _ in range(300):
        out = loss(train[torch.randint(len(train), (256,))])
        optimizer.zero_grad()
        out["loss_separability"].backward()
        optimizer.step()

    def earned(lift):  # separability reward per rollout, on fresh paired rollouts
        return torch.stack([transform(rollouts(lift))["next", SEPARABILITY_REWARD].sum(1) for _ in range(4)]).mean()

    lifted, idle = earned(True), earned(False)
    assert lifted > idle + 0.6, (lifted, idle)  # measured: 1.43 against 0.29


def test_paired_reset_and_library_relabel():
    names = ["a", "b", "c"]
    reset = exploration.paired_intervention_reset(6, names, ["b"], {"b": (-0.5, 0.5)}, torch.Generator().manual_seed(1))
    values, mask = reset["intervention", "values"], reset["intervention", "mask"]
    assert torch.equal(values[:3, 1], values[3:, 1]) and values[:3, 1].unique().numel() == 3
    assert (values[:, 1].abs() <= 0.5).all() and mask[:, 1].all() and not mask[:, [0, 2]].any()
    env = FactoredPOMDPEnv("probe_mass", num_envs=4)
    library = exploration.SkillLibrary("metra", 32, env.action_spec, skill_dim=4, num_cells=16, depth=1,
                                       separability_weight=2.5)
    off = exploration.SkillLibrary("metra", 32, env.action_spec, skill_dim=4, num_cells=16, depth=1)
    off.network.load_state_dict(library.network.state_dict())
    batch = TensorDict({"observation": torch.randn(5, 32), ("next", "observation"): torch.randn(5, 32),
                        "skill": torch.nn.functional.normalize(torch.randn(5, 4), dim=-1),
                        ("next", SEPARABILITY_REWARD): torch.randn(5, 1)}, [5])
    with_sep = library.relabel(batch.clone())["next", "intrinsic_reward"]
    plain = off.relabel(batch.clone())["next", "intrinsic_reward"]
    assert torch.allclose(with_sep, plain + 2.5 * batch["next", SEPARABILITY_REWARD])
    with pytest.raises(ValueError, match="separability_weight"):
        exploration.SkillLibrary("metra", 32, env.action_spec, separability_weight=-1.0)
    with pytest.raises(RuntimeError, match="separability_weight > 0"):
        off.train_separability(batch)


def test_window_cuts_segments_from_the_end_and_rewards_only_its_steps():
    torch.manual_seed(0)
    obs = torch.randn(4, 11, 3)  # 10 steps, k = 3, window 7: two segments ending at step 10 (steps 4..9 rewarded)
    transform = SeparabilityRewardTransform(SegmentEncoder(3, 4, 8, hidden=16), 3, window=7)
    rollouts = _rollouts(obs)
    seg = transform.segments(rollouts)
    assert seg.batch_size == (2, 4)
    assert torch.equal(seg["segments", "anchor"][0, 0], obs[0, 4:8])
    assert torch.equal(seg["segments", "anchor"][1, 1], obs[1, 7:11])
    assert torch.equal(seg["segments", "positive"][1, 1], obs[3, 7:11])
    reward = transform(rollouts)["next", SEPARABILITY_REWARD][..., 0]
    assert (reward[:, :4] == 0).all() and (reward[:, 4:] != 0).all()
    whole = SeparabilityRewardTransform(transform.encoder, 3, window=50)  # longer than the rollout: its whole segments
    assert whole.segments(rollouts).batch_size == (3, 4)
    with pytest.raises(ValueError, match="window"):
        SeparabilityRewardTransform(transform.encoder, 3, window=2)


def test_the_derived_window_shows_probe_masses_to_a_lifting_skill():
    """reveal_horizon of probe_mass's masses (fewest steps under a constant action until they show) is where a
    rollout that holds the lift action first reveals them, and separability_lengths' window then covers revealed
    steps only; the 48-step rollouts the rounds used before never reveal a mass."""
    base = FactoredPOMDPEnv("probe_mass", num_envs=8, seed=0)
    env = TransformedEnv(base, InitTracker())
    h = exploration.reveal_horizon(base, ["mass_a", "mass_b"])
    assert exploration.reveal_horizon(base, ["agent_x", "lift"]) == 0  # observed factors show from the start
    lengths = exploration.separability_lengths(h, episode_length=200, segment_length=8)
    assert lengths["rollout_length"] == min(200, 2 * h + 8) and lengths["segment_window"] % 8 == 0
    assert lengths["rollout_length"] - lengths["segment_window"] >= h
    names = list(base.factor_names)
    reset = exploration.paired_intervention_reset(8, names, ["mass_a", "mass_b", "agent_x"],
                                                  {"mass_a": (-1, 1), "mass_b": (-1, 1), "agent_x": (0.0, 0.0)},
                                                  torch.Generator().manual_seed(0))
    reset["intervention", "values"][:, names.index("lift")] = -0.95  # the middle of lift's init range
    reset["intervention", "mask"][:, names.index("lift")] = True
    roll = exploration.rollout_policy(env, _lift_policy(True), lengths["rollout_length"], reset)
    shown = base.revealed(roll["next", "state_factors"], roll["action"])[..., names.index("mass_a")]  # [8, T]
    first = shown.float().argmax(1) + 1  # the step after which each row first shows mass_a (dynamics noise: spread)
    assert shown.any(1).all() and (first >= 0.7 * h).all() and (first <= 1.2 * h).all(), (first, h)
    assert shown[:, -lengths["segment_window"]:].float().mean() > 0.95  # the window sees the mass
    assert shown[:, :lengths["rollout_length"] - lengths["segment_window"]].float().mean() < 0.25


def test_paired_segments_and_scoring_with_the_librarys_encoder():
    """One paired set per candidate (every factor intervened): [C, W, 2V] segments, C x 2V x T env steps stored;
    scoring with the library's encoder fine-tunes that very encoder; without separability it is refused."""
    torch.manual_seed(0)
    env = TransformedEnv(FactoredPOMDPEnv("probe_mass", num_envs=4, seed=0), InitTracker())
    library = exploration.SkillLibrary("metra", 32, env.action_spec, skill_dim=4, num_cells=16, depth=1,
                                       separability_weight=1.0, segment_length=3, segment_window=6, encoder_dim=8,
                                       encoder_hidden=16)
    names = list(env.base_env.factor_names)
    data = exploration.ExplorationData()
    skills = exploration.prior_skills(2, 4, 0)
    seg = exploration.paired_segments(env, library.actor, lambda z: library.make_env(env, z), skills,
                                      ["mass_a", "mass_b"], factor_names=names,
                                      ranges={"mass_a": (-1, 1), "mass_b": (-1, 1)}, length=10,
                                      transform=library.separability_reward, generator=torch.Generator().manual_seed(0),
                                      data=data)
    assert seg.batch_size == (2, 2, 4) and seg["segments", "anchor"].shape[-2:] == (4, 32)
    assert data.frames == 2 * 4 * 10 and len(data.batches) == 2
    first = data.batches[0]["next", "state_factors"][:, 0]
    assert torch.equal(first[:2, 2:4], first[2:, 2:4]) and not torch.equal(first[0, 2:4], first[1, 2:4])
    before = [p.detach().clone() for p in library.encoder.parameters()]
    scores, _ = exploration.score_skills(seg, updates=3, encoder=library.encoder, optimizer=library.encoder_optimizer)
    assert scores.shape == (2,) and torch.isfinite(scores).all()
    assert any(not torch.equal(a, b) for a, b in zip(before, library.encoder.parameters()))
    off = exploration.SkillLibrary("metra", 32, env.action_spec, skill_dim=4, num_cells=16, depth=1)
    with pytest.raises(ValueError, match="scoring_encoder='library' needs"):
        exploration.mist_probing(off, env, 0, data=data, candidates=2, factors=["mass_a"], rollout_length=10,
                                 segment_length=3, frames_per_batch=40, scoring="joint", scoring_encoder="library")
    assert exploration.scoring_frames("joint", candidates=3, factors=2, num_envs=8, rollout_length=92) == 3 * 8 * 92
    assert exploration.scoring_frames("per_factor", candidates=3, factors=2, num_envs=8, rollout_length=48) == 2304



def _pair_sets(informative: bool, *, v=4, t=24, d=6, k=4, generator=None):
    """Two sets of paired rollouts [2V, T] at the same V factor values, cut into segment sets [2, W, 2V]:
    ``informative`` rows carry their value in every observation, plus noise; the others a random code per
    rollout, which an encoder can pair up only by memorising it."""
    sets = []
    for _ in range(2):
        if informative:
            value = torch.linspace(-1, 1, v).repeat(2)[:, None, None]
            obs = value.expand(2 * v, t + 1, d) + 0.05 * torch.randn(2 * v, t + 1, d, generator=generator)
        else:
            code = torch.randn(2 * v, 1, d, generator=generator)
            obs = code.expand(2 * v, t + 1, d) + 0.05 * torch.randn(2 * v, t + 1, d, generator=generator)
        sets.append(SeparabilityRewardTransform(torch.nn.Identity(), k).segments(_rollouts(obs)))
    return torch.stack(sets)


def test_heldout_scoring_sees_through_memorised_segments():
    """In-sample, an encoder that memorises a candidate's few segments scores it as separable as one whose
    segments carry the factor (here a little better); on rollouts it did not train on, only the informative
    candidate scores below Eq. 5's floor (log 4 for three negatives)."""
    g = torch.Generator().manual_seed(0)
    segments = torch.stack([_pair_sets(True, generator=g), _pair_sets(False, generator=g)])  # [C=2, 2, W, 2V]
    floor = math.log(4)
    in_sample, stats_in = exploration.score_skills(segments[:, 0], updates=300, hidden=64, split="in_sample")
    heldout, stats_out = exploration.score_skills(segments, updates=300, hidden=64, split="heldout")
    assert stats_in["infonce_identical"] == stats_out["infonce_identical"] == pytest.approx(floor)
    assert in_sample[1] < in_sample[0] + 0.05 < 0.5 * floor  # memorised: no worse in-sample
    assert heldout[0] < 0.5 * floor and heldout[1] > 0.9 * floor  # held out: the code is no better than chance


def test_heldout_scoring_checks_its_input_and_leaves_the_given_encoder_alone():
    g = torch.Generator().manual_seed(1)
    segments = torch.stack([_pair_sets(True, generator=g)])
    with pytest.raises(ValueError, match=r"split='heldout' takes segments \[C, 2"):
        exploration.score_skills(segments[:, 0], updates=1, split="heldout")
    with pytest.raises(ValueError, match="split"):
        exploration.score_skills(segments, updates=1, split="crossfit")
    encoder = SegmentEncoder(6, 5, 32, hidden=64)
    before = [p.detach().clone() for p in encoder.parameters()]
    scores, _ = exploration.score_skills(segments, updates=3, encoder=encoder, split="heldout")
    assert scores.shape == (1,) and all(torch.equal(a, b) for a, b in zip(before, encoder.parameters()))


def test_scoring_split_auto_is_heldout_where_it_can_run():
    resolve = exploration.resolve_scoring_split
    assert resolve("auto", scoring="joint", num_envs=8) == "heldout"
    assert resolve("auto", scoring="joint", num_envs=16) == "heldout"
    for scoring, n in (("joint", 4), ("joint", 6), ("joint", 10), ("per_factor", 8)):
        assert resolve("auto", scoring=scoring, num_envs=n) == "in_sample"
    assert resolve("in_sample", scoring="joint", num_envs=8) == "in_sample"
    with pytest.raises(ValueError, match="scoring_split"):
        resolve("both", scoring="joint", num_envs=8)
