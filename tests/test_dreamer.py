import dataclasses

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.trainers.algorithms.dreamer_v3 import DreamerV3OptimizationStepper, DreamerV3Optimizer

from mist_torchrl.envs import add_recurrent_primer, make_env
from mist_torchrl.world_model import make_dreamer_v3

TINY = dict(hidden_dim=16, rnn_hidden_dim=16, num_categoricals=4, num_classes=4, obs_embed_dim=16, mlp_layers=1,
            num_blocks=4, imagination_horizon=4)


def _parts(task="default", **kw):
    env = make_env("factored", task=task, num_envs=1)
    obs_key = env.base_env.obs_key
    parts = make_dreamer_v3(obs_key=obs_key, obs_shape=tuple(env.observation_spec[obs_key].shape[1:]),
                            action_spec=env.action_spec, **{**TINY, **kw})
    return env, parts


def _real_batch(env, parts, B=4, T=12):
    """[B, T] slices from real episodes, starting at the episode start."""
    env = make_env("factored", task=env.base_env.spec_.name, num_envs=B)
    td = env.rollout(T)
    td.update(parts.sample_template(B, T))
    return td


def test_first_observation_is_encoded():
    env, parts = _parts()
    batch = _real_batch(env, parts)
    assert batch["is_init"][:, 0].all()
    torch.manual_seed(0)
    out = parts.world_model(batch.clone())
    changed = batch.clone()
    changed["observation"][:, 0] += 1.0
    torch.manual_seed(0)
    out2 = parts.world_model(changed)
    # The first observation reaches the first prior (through state_0), as in the collection policy.
    assert not torch.allclose(out["next", "prior_logits"][:, 0], out2["next", "prior_logits"][:, 0])
    assert torch.equal(out["belief"][:, 0], torch.zeros_like(out["belief"][:, 0]))


def test_first_action_is_not_dropped_at_episode_start():
    env, parts = _parts()
    batch = _real_batch(env, parts)
    torch.manual_seed(0)
    out = parts.world_model(batch.clone())
    changed = batch.clone()
    changed["action"][:, 0] = -changed["action"][:, 0]
    torch.manual_seed(0)
    out2 = parts.world_model(changed)
    assert not torch.allclose(out["next", "prior_logits"][:, 0], out2["next", "prior_logits"][:, 0])
    assert torch.equal(out["action"][:, 0], batch["action"][:, 0])


def test_world_model_start_matches_policy_start():
    """The slice start and the policy's episode start compute the same posterior."""
    env, parts = _parts()
    batch = _real_batch(env, parts, B=3, T=4)
    policy_env = add_recurrent_primer(make_env("factored", task="default", num_envs=3), state_dim=parts.state_dim,
                                      belief_dim=parts.belief_dim)
    td = policy_env.reset()
    td["observation"] = batch["observation"][:, 0]
    posterior = parts.world_model[0].posterior
    encoder = parts.world_model[0].encoder
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        parts.policy(td)
        expected_logits, _ = posterior(torch.zeros(3, parts.belief_dim), encoder(batch["observation"][:, 0]))
        got_logits, _ = posterior(td["belief"], td["encoded_latents"])
    assert torch.equal(td["belief"], torch.zeros_like(td["belief"]))
    assert torch.allclose(got_logits, expected_logits)


def test_recurrent_state_resets_between_episodes():
    env, parts = _parts()
    penv = add_recurrent_primer(make_env("factored", task="default", num_envs=2), state_dim=parts.state_dim,
                                belief_dim=parts.belief_dim)
    penv.base_env.spec_ = dataclasses.replace(penv.base_env.spec_, episode_length=3)
    with torch.no_grad():
        td = penv.rollout(7, policy=parts.policy, break_when_any_done=False)
    starts = td["is_init"].squeeze(-1)
    assert starts[:, 0].all() and starts[:, 3].all() and starts[:, 6].all()
    assert (td["belief"][starts] == 0).all()
    assert (td["belief"][~starts].abs().sum(-1) > 0).all()


@pytest.mark.parametrize("task", ["default", "pixels"])
def test_update_trains_every_part_and_lowers_model_loss(task):
    env, parts = _parts(task, cnn_depth=4)
    batch = _real_batch(env, parts, B=4, T=8)
    optimizer = DreamerV3Optimizer(parts.loss.parameters(), lr=3e-3, warmup_steps=0)
    stepper = DreamerV3OptimizationStepper(parts.loss, optimizer, parts.target_updater, compile_train_step=False,
                                           cudagraph=False)
    encoder = parts.world_model[0].encoder
    actor_params = list(parts.actor.parameters())
    before = [p.detach().clone() for p in actor_params]
    first = stepper.step(None, batch.clone())
    for name, module in {"encoder": encoder, "prior": parts.world_model[2].rssm_prior,
                         "value": parts.value}.items():
        grads = [p.grad for p in module.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads), name
        assert any(g.abs().sum() > 0 for g in grads), name
    for _ in range(25):
        last = stepper.step(None, batch.clone())
    assert any(not torch.equal(p, b) for p, b in zip(actor_params, before))
    def model_total(m):
        return sum(v for k, v in m.items() if k.startswith("loss_model"))

    assert model_total(last) < 0.8 * model_total(first)


def test_non_finite_loss_stops_before_the_optimizer_step():
    """A NaN reward makes the model loss NaN: the checked stepper raises and no weight or optimizer state moves."""
    from mist_torchrl.training import CheckedOptimizationStepper, NonFiniteLossError

    env, parts = _parts()
    batch = _real_batch(env, parts, B=2, T=6)
    optimizer = DreamerV3Optimizer(parts.loss.parameters(), lr=3e-3, warmup_steps=0)
    stepper = CheckedOptimizationStepper(parts.loss, optimizer, parts.target_updater, compile_train_step=False,
                                         cudagraph=False)
    stepper.step(None, batch.clone())  # one good update: the optimizer has state to protect
    weights = {k: v.detach().clone() for k, v in parts.loss.named_parameters()}
    moments = [{k: v.clone() for k, v in s.items() if torch.is_tensor(v)} for s in optimizer.state.values()]
    assert moments and all(m for m in moments)
    poisoned = batch.clone()
    poisoned["next", "reward"][0, 3] = float("nan")
    with pytest.raises(NonFiniteLossError, match="non-finite loss term 'loss_model_reward'.*update 2"):
        stepper.step(None, poisoned)
    after = dict(parts.loss.named_parameters())
    assert all(torch.equal(weights[k], after[k]) for k in weights), [k for k in weights if not torch.equal(
        weights[k], after[k])][:5]
    # Buffers that a forward pass updates (the actor's return normaliser) stay finite too.
    assert all(torch.isfinite(v).all() for v in parts.loss.state_dict().values() if v.is_floating_point())
    for before, state in zip(moments, optimizer.state.values()):
        assert all(torch.equal(v, state[k]) for k, v in before.items())
    stepper.step(None, batch.clone())  # and training goes on from the good weights


def test_policy_acts_within_bounds():
    env, parts = _parts()
    penv = add_recurrent_primer(make_env("factored", task="default", num_envs=4), state_dim=parts.state_dim,
                                belief_dim=parts.belief_dim)
    with torch.no_grad():
        td = penv.rollout(5, policy=parts.policy)
    assert td["action"].abs().max() <= 1.0 and td["action"].shape == (4, 5, 2)
