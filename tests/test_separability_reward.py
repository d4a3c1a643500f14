"""Segment separability as the exploration policy's reward: SeparabilityRewardTransform, the skill library's
separability rounds (mist_torchrl.exploration.probing.separability_library_phase)."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv

from mist_torchrl.envs import FactoredPOMDPEnv
from mist_torchrl.exploration import (
    SEPARABILITY_REWARD,
    SegmentEncoder,
    SegmentSeparabilityLoss,
    SeparabilityRewardTransform,
    probing,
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
        reset = probing.paired_intervention_reset(8, names, ["mass_a", "mass_b"], ranges, generator)
        return probing.rollout_policy(env, _lift_policy(lift), 96, reset)  # lifted from about step 45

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
    reset = probing.paired_intervention_reset(6, names, ["b"], {"b": (-0.5, 0.5)}, torch.Generator().manual_seed(1))
    values, mask = reset["intervention", "values"], reset["intervention", "mask"]
    assert torch.equal(values[:3, 1], values[3:, 1]) and values[:3, 1].unique().numel() == 3
    assert (values[:, 1].abs() <= 0.5).all() and mask[:, 1].all() and not mask[:, [0, 2]].any()
    env = FactoredPOMDPEnv("probe_mass", num_envs=4)
    library = probing.SkillLibrary("metra", 32, env.action_spec, skill_dim=4, num_cells=16, depth=1,
                                   separability_weight=2.5)
    off = probing.SkillLibrary("metra", 32, env.action_spec, skill_dim=4, num_cells=16, depth=1)
    off.network.load_state_dict(library.network.state_dict())
    batch = TensorDict({"observation": torch.randn(5, 32), ("next", "observation"): torch.randn(5, 32),
                        "skill": torch.nn.functional.normalize(torch.randn(5, 4), dim=-1),
                        ("next", SEPARABILITY_REWARD): torch.randn(5, 1)}, [5])
    with_sep = library.relabel(batch.clone())["next", "intrinsic_reward"]
    plain = off.relabel(batch.clone())["next", "intrinsic_reward"]
    assert torch.allclose(with_sep, plain + 2.5 * batch["next", SEPARABILITY_REWARD])
    with pytest.raises(ValueError, match="separability_weight"):
        probing.SkillLibrary("metra", 32, env.action_spec, separability_weight=-1.0)
    with pytest.raises(RuntimeError, match="separability_weight > 0"):
        off.train_separability(batch)
