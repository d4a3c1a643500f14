"""Explorers that read the world model's latent (mist_torchrl.exploration.latent; paper Appendix C): the latent a
transform computes while the env steps is the world model's own posterior, it restarts with an episode, skill
losses never reach the world model, and the world model trains on the explorer's batches."""

import copy

import agents
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from mist_torchrl import exploration
from mist_torchrl.exploration.latent import LATENT, LATENT_STATE, LatentWorldModel
from mist_torchrl.training.replay import replay_keys


def _setup(num_envs=4, updates_per_frame=0.05):
    """probe_mass and the world model an explorer reads with ``skills.input=latent``, as the recipe builds it on
    preset=debug: a plain DreamerV3 of the debug sizes (from the global RNG), trained on the explorer's batches."""
    env = agents.env_factory("factored", "probe_mass")(num_envs=num_envs, seed=3)
    parts = agents.agent(env, dreamer=agents.DEBUG_DREAMER, mist=False)
    latent = LatentWorldModel(parts, updates_per_frame=updates_per_frame, batch_size=4, seq_len=8, model_lr=3e-3,
                              size=10_000, device=torch.device("cpu"))
    return env, latent


def _constant_policy(env, value=0.3):
    dim = env.action_spec.shape[-1]
    return TensorDictModule(lambda o: torch.full((*o.shape[:-1], dim), value), in_keys=["observation"],
                            out_keys=["action"])


def test_the_latent_read_while_stepping_is_the_world_models_posterior():
    """Same random draws (a constant policy, the same seed): the recurrent latent the transform writes at every
    step equals ``posterior_features``, the world model's posterior over the whole rollout, which the probes read."""
    env, latent = _setup(num_envs=3)
    stepped = TransformedEnv(env, latent.make_transform(), auto_unwrap=False)
    check_env_specs(stepped)
    torch.manual_seed(5)
    roll = stepped.rollout(12, _constant_policy(env), break_when_any_done=False)
    torch.manual_seed(5)
    expected = exploration.posterior_features(latent.parts, roll)
    got = roll.get(("next", LATENT)).reshape(expected.shape)
    assert got.shape[-1] == latent.dim == latent.parts.state_dim + latent.parts.belief_dim
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    # the first observation's latent: belief 0 and the posterior of o_0 (deterministic probabilities)
    first = roll.get(LATENT)[:, 0]
    belief = first[:, latent.parts.state_dim:]
    assert torch.equal(belief, torch.zeros_like(belief))
    probs = latent.parts.posterior_probs(roll.get("observation")[:, 0], belief)
    torch.testing.assert_close(first[:, :latent.parts.state_dim], probs)


def test_a_partial_reset_restarts_the_latent_of_the_envs_that_reset_only():
    env, latent = _setup(num_envs=3)
    stepped = TransformedEnv(env, latent.make_transform(), auto_unwrap=False)
    roll = stepped.rollout(5, _constant_policy(env), break_when_any_done=False)
    carried = roll[:, -1].get("next").clone()
    assert carried.get((LATENT_STATE, "belief")).abs().sum(-1).min() > 0
    carried.set("_reset", torch.tensor([[False], [True], [False]]))
    out = stepped.reset(carried)
    belief = out.get((LATENT_STATE, "belief"))
    assert torch.equal(belief[1], torch.zeros_like(belief[1]))
    for row in (0, 2):
        assert torch.equal(belief[row], carried.get((LATENT_STATE, "belief"))[row])
        assert torch.equal(out.get(LATENT)[row], carried.get(LATENT)[row])


@pytest.mark.parametrize("method", ["metra", "diayn", "plan2explore"])
def test_skill_losses_never_reach_the_world_model_it_trains_on_its_own(method):
    """With a world-model rate too small for one update, SAC and the skill loss update (on the latent) and the world
    model stays bitwise the same; at 0.05 updates per env step it takes that many updates and its loss falls."""
    env, frozen = _setup(updates_per_frame=1e-9)
    obs_dim = int(env.observation_spec["observation"].shape[-1])

    def explorer(latent):
        if method == "plan2explore":
            return exploration.DisagreementExplorer(obs_dim, env.action_spec, members=2, ensemble_hidden=16,
                                                    num_cells=16, batch_size=32, latent=latent)
        return exploration.SkillLibrary(method, obs_dim, env.action_spec, skill_dim=2, num_cells=16, batch_size=32,
                                        latent=latent)

    library = explorer(frozen)
    assert library.obs_key == LATENT
    before = copy.deepcopy(frozen.parts.loss.model_loss.state_dict())
    keep = replay_keys(frozen.parts.loss)
    exploration.collect(library.make_env(env), library.actor, 400, frames_per_batch=200,
                        data=exploration.ExplorationData(), on_batch=library.train_on, keep=keep)
    assert library.updates > 0 and frozen.updates == 0
    sample = library.buffer.sample()
    assert sample.get(LATENT).shape[-1] == frozen.dim
    after = frozen.parts.loss.model_loss.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)

    env, trained = _setup(updates_per_frame=0.05)
    library = explorer(trained)
    exploration.collect(library.make_env(env), library.actor, 2000, frames_per_batch=200,
                        data=exploration.ExplorationData(), on_batch=library.train_on, keep=keep)
    assert trained.updates == 100
    first, last = trained.losses[0]["loss_model_reco"], trained.losses[-1]["loss_model_reco"]
    assert last < 0.7 * first, (first, last)


def test_bad_latent_is_refused_before_any_compute():
    env, latent = _setup()
    obs_dim = int(env.observation_spec["observation"].shape[-1])
    with pytest.raises(TypeError, match="latent must be a LatentWorldModel or None, got DreamerV3Parts"):
        exploration.SkillLibrary("metra", obs_dim, env.action_spec, latent=latent.parts)
    with pytest.raises(ValueError, match="updates_per_frame must be a number > 0, got 0"):
        LatentWorldModel(latent.parts, updates_per_frame=0)
    with pytest.raises(RuntimeError, match="append it to an env"):
        latent.make_transform()(TensorDict({}, []))
