"""The MIST-state transform: online filtering that matches the world model's offline filter."""

from importlib import resources

import pytest
import torch
import yaml
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from mist_torchrl.agent import load_agent, make_agent
from mist_torchrl.envs import make_env
from mist_torchrl.policies.mist_state import MIST_OBS, MistStateTransform
from mist_torchrl.training.checkpoint import save_checkpoint


def _agent(structure=True):
    from test_agent import _spec

    torch.manual_seed(0)
    parts = make_agent(_spec(structure))
    if structure:  # a mask that closes some coordinates, as a trained one does
        with torch.no_grad():
            parts.structure.mask.b_gate.copy_(torch.linspace(-1.5, 1.5, 32))
    return parts


def _short_env(num_envs, seed=0, episode_length=7):
    spec = yaml.safe_load((resources.files("mist_torchrl.envs") / "specs" / "default.yaml").read_text())
    spec["episode_length"] = episode_length
    return make_env("factored", spec=spec, num_envs=num_envs, seed=seed)


def _offline(parts, observation, action, is_init, *, features):
    """The world model's filter over stored episodes ``[B, T]``, step by step (mode of z)."""
    def posterior(belief, obs):
        logits, _ = parts.posterior_net(belief, parts.encoder(obs))
        return torch.nn.functional.one_hot(logits.argmax(-1), logits.shape[-1]).float().flatten(-2)

    out, B, T = [], observation.shape[0], observation.shape[1]
    state = belief = None
    with torch.no_grad():
        for t in range(T):
            start = is_init[:, t, 0]
            fresh = torch.zeros(B, parts.belief_dim)
            if belief is None:
                belief = fresh
            else:
                _, _, belief = parts.prior_net(state, belief, action[:, t - 1])
                belief = torch.where(start[:, None], fresh, belief)
            state = posterior(belief, observation[:, t])
            latent = torch.cat([state, belief], -1)
            out.append(parts.structure.masked(state, belief, frozen=True)[0] if features == "mist" else latent)
    return torch.stack(out, 1)


@pytest.mark.parametrize("features", ["mist", "latent"])
def test_online_features_equal_the_offline_filter_across_episodes(features):
    parts = _agent()
    env = _short_env(3)
    env.append_transform(MistStateTransform(parts, features=features))
    check_env_specs(env)
    td = env.rollout(17, break_when_any_done=False)  # three episodes of 7 steps, auto-reset between them
    assert td["is_init"][:, [0, 7, 14]].all() and td["is_init"].sum() == 9
    expected = _offline(parts, td["observation"], td["action"], td["is_init"], features=features)
    assert torch.allclose(td[MIST_OBS], expected, atol=1e-6)
    if features == "mist":  # closed coordinates read 0, open ones carry the latent
        closed = parts.structure.mask.b_gate < -1.0
        assert (td[MIST_OBS][..., closed] == 0).all() and td[MIST_OBS][..., ~closed].abs().sum() > 0


def test_partial_reset_restarts_only_the_envs_that_reset():
    parts = _agent()
    env = _short_env(3, episode_length=50)
    env.append_transform(MistStateTransform(parts))
    td = env.reset()
    for _ in range(4):
        td = env.step_mdp(env.rand_step(td))
    before = td.clone()
    assert (before["mist", "belief"].abs().sum(-1) > 0).all()
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    after = env.reset(td)
    assert (after["mist", "belief"][0] == 0).all()  # env 0 starts again from h = 0 ...
    assert torch.equal(after["mist", "belief"][1:], before["mist", "belief"][1:])  # ... the others carry on
    assert torch.equal(after[MIST_OBS][1:], before[MIST_OBS][1:])


def test_features_follow_a_mask_update_and_bad_input_is_named():
    parts = _agent()
    env = _short_env(2)
    env.append_transform(MistStateTransform(parts))
    a = env.rollout(3)[MIST_OBS]
    with torch.no_grad():
        parts.structure.mask.b_gate.fill_(-5.0)  # the world model changes elsewhere: the transform reads it now
    torch.manual_seed(0)
    assert a.abs().sum() > 0 and env.rollout(3)[MIST_OBS].abs().sum() == 0
    with pytest.raises(ValueError, match="features must be one of mist, latent"):
        MistStateTransform(parts, features="masked")
    with pytest.raises(ValueError, match="needs a MIST-WM agent"):
        MistStateTransform(_agent(structure=False))
    with pytest.raises(RuntimeError, match="append it to an env"):
        MistStateTransform(parts)(TensorDict({"observation": torch.zeros(2, 32)}, [2]))


def _make_worker(path):
    parts, _ = load_agent(path)
    env = _short_env(1)
    env.append_transform(MistStateTransform(parts, features="latent"))
    return env


def test_collectors_with_serial_and_parallel_envs_from_a_checkpoint(tmp_path):
    parts = _agent()
    save_checkpoint(tmp_path, state={"agent": parts.spec, "loss": parts.loss.state_dict(), "counters": {"frames": 0}})
    env = _make_worker(tmp_path)
    collector = Collector(env, None, frames_per_batch=20, total_frames=20)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch[MIST_OBS].shape[-1] == 32 and batch[MIST_OBS].abs().sum() > 0
    penv = ParallelEnv(2, lambda: _make_worker(tmp_path))
    try:
        check_env_specs(penv)
        td = penv.rollout(9, break_when_any_done=False)
    finally:
        penv.close()
    # Each worker filters its own episodes: row by row, the features are the offline filter's.
    obs, action, init = (td[k].reshape(2, 9, -1) for k in ("observation", "action", "is_init"))
    expected = _offline(parts, obs, action, init.bool(), features="latent")
    assert torch.allclose(td[MIST_OBS].reshape(2, 9, -1), expected, atol=1e-6)
