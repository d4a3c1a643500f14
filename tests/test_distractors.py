"""DistractorTransform on the built-in env (pure torch) and on a simulator suite."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mist_torchrl import keys
from mist_torchrl.envs import DistractorTransform, make_env


def _env(**kwargs):
    return make_env("factored", task="default", num_envs=3, seed=0, transforms=[DistractorTransform(**kwargs)])


def test_append_specs_names_and_dims():
    env = _env(random_walks=2, oscillators=1, controllable=1)
    check_env_specs(env)
    base = make_env("factored", task="default", num_envs=3)
    td = env.rollout(5)
    assert td[keys.OBSERVATION].shape[-1] == base.observation_spec[keys.OBSERVATION].shape[-1] + 4
    names = env.suite_info.factor_names
    assert names[-4:] == ("distractor/walk0", "distractor/walk1", "distractor/osc0", "distractor/ctrl0")
    assert td[keys.STATE_FACTORS].shape[-1] == len(names)
    # The appended observation coordinates are the processes themselves.
    assert torch.equal(td[keys.OBSERVATION][..., -4:], td[keys.STATE_FACTORS][..., -4:])


def test_processes_behave_as_documented():
    t = DistractorTransform(random_walks=1, oscillators=1, controllable=1, step_std=0.05, control_gain=0.2)
    env = make_env("factored", task="default", num_envs=2, seed=0, transforms=[t])
    td = env.reset()
    x0 = td[keys.STATE_FACTORS][..., -3:].clone()
    td["action"] = torch.ones(2, env.action_spec.shape[-1])
    out = env.step(td)["next", keys.STATE_FACTORS][..., -3:]
    walk_step = (out[:, 0] - x0[:, 0]).abs()
    assert (walk_step > 0).all() and (walk_step < 0.5).all()
    expected_ctrl = (x0[:, 2] + 0.2).clamp(-1, 1)  # action +1 moves the controllable variable by the gain
    assert torch.allclose(out[:, 2], expected_ctrl)
    assert torch.allclose(out[:, 1], torch.sin(t._omega[:, 0] * 1 + t._phase[:, 0]))


def test_controllable_ignores_nothing_and_reward_unchanged():
    """The distractors never touch the env: same seed, same actions -> same rewards with or without them."""
    actions = torch.rand(6, 3, 2) * 2 - 1
    rewards = []
    for transforms in ([], [DistractorTransform(random_walks=1, controllable=2)]):
        env = make_env("factored", task="default", num_envs=3, seed=4, transforms=transforms)
        td = env.reset()
        r = []
        for a in actions:
            td["action"] = a
            td = env.step(td)
            r.append(td["next", keys.REWARD])
            td = env.step_mdp(td)
        rewards.append(torch.stack(r))
    assert torch.equal(rewards[0], rewards[1])


def test_mix_is_an_orthogonal_rotation():
    torch.manual_seed(1)  # the same random actions for both rollouts
    appended = _env(random_walks=2, controllable=1).rollout(4)[keys.OBSERVATION]
    torch.manual_seed(1)
    mixed = _env(random_walks=2, controllable=1, mode="mix").rollout(4)[keys.OBSERVATION]
    assert mixed.shape == appended.shape and not torch.allclose(mixed, appended)
    assert torch.allclose(mixed.norm(dim=-1), appended.norm(dim=-1), atol=1e-4)


def test_pixels_draw_markers():
    env = make_env("factored", task="pixels", num_envs=2, seed=0,
                   transforms=[DistractorTransform(random_walks=1, oscillators=1, obs_key=keys.PIXELS)])
    check_env_specs(env)
    pixels = env.rollout(3)[keys.PIXELS]
    band = pixels[..., -16:, :]  # two processes: two 8-row bands at the bottom (64 // (4 * 2))
    assert (band == 255).any() and ((band == 0) | (band == 255)).all()


def test_bad_arguments():
    with pytest.raises(ValueError, match="at least one process"):
        DistractorTransform()
    with pytest.raises(ValueError, match="mode must be"):
        DistractorTransform(random_walks=1, mode="blend")


@pytest.mark.dmc
def test_distractors_on_dmc_states():
    env = make_env("dmc", task="cheetah-run", num_envs=2, seed=0,
                   transforms=[DistractorTransform(random_walks=1, oscillators=1, controllable=1)])
    check_env_specs(env)
    td = env.rollout(3)
    assert td[keys.OBSERVATION].shape[-1] == 17 + 3 and td[keys.STATE_FACTORS].shape[-1] == 18 + 3
