"""``env.batched=true`` for ``env=dmc``: :class:`BatchedDMControlEnv` against the default path.

The default path is ``SerialEnv`` over one ``DMControlWrapper`` per env. The batched env must give
the same specs and, for the same seeds and actions, the same values of every key: through
``rollout``, partial resets, simulator errors and the recipe's collector with its policy.
"""

import agents
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from test_recipe import run_recipe
from torchrl.envs.utils import check_env_specs

from mist_torchrl import keys
from mist_torchrl.envs import make_env

pytestmark = pytest.mark.dmc


def _pair(**kwargs):
    opts = {"task": "cheetah-run", "num_envs": 3, "seed": 3, **kwargs}
    return make_env("dmc", batched=False, **opts), make_env("dmc", batched=True, **opts)


def _assert_same(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].dtype == b[key].dtype, key
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize("from_pixels", [False, True], ids=["states", "pixels"])
def test_specs_and_values_match_the_serial_path(from_pixels):
    serial, batched = _pair(from_pixels=from_pixels, max_episode_steps=6)
    check_env_specs(batched)
    for name in ("observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec", "full_state_spec"):
        assert getattr(serial, name) == getattr(batched, name), name
    assert serial.suite_info == batched.suite_info
    out = []
    for env in (serial, batched):
        env.set_seed(3)  # check_env_specs moved the batched env's tasks on
        torch.manual_seed(1)
        out.append(env.rollout(14 if not from_pixels else 7, break_when_any_done=False))  # crosses episode ends
    _assert_same(*out)
    assert out[1]["next", "done"].any() and out[1]["next", keys.REWARD].abs().sum() > 0
    assert out[1]["next", keys.STATE_FACTORS].shape[-1] == len(batched.suite_info.factor_names)
    serial.close(), batched.close()


@pytest.mark.parametrize("action_repeat", [1, 3])
def test_action_repeat_and_seed_chain_match(action_repeat):
    serial, batched = _pair(action_repeat=action_repeat)
    assert serial.set_seed(11) == batched.set_seed(11)  # the same next seed of TorchRL's chain
    out = []
    for env in (serial, batched):
        torch.manual_seed(2)
        out.append(env.rollout(5))
    _assert_same(*out)
    # Different envs of the batch got different seeds: their first observations differ.
    first = out[1][keys.OBSERVATION][:, 0]
    assert not torch.equal(first[0], first[1])


def test_partial_reset_resets_only_the_flagged_envs():
    serial, batched = _pair()
    outs = []
    for env in (serial, batched):
        torch.manual_seed(4)
        td = env.reset()
        td = env.rand_step(td)
        td = env.step_mdp(td)
        before = td[keys.STATE_FACTORS].clone()
        reset = TensorDict({"_reset": torch.tensor([[True], [False], [True]])}, [3])
        after = env.reset(reset.update(td.exclude("_reset")))
        assert torch.equal(after[keys.STATE_FACTORS][1], before[1])  # env 1 kept its episode
        assert not torch.equal(after[keys.STATE_FACTORS][0], before[0])
        outs.append(after)
    _assert_same(*outs)


def test_physics_error_ends_only_that_episode(monkeypatch):
    from dm_control.rl.control import PhysicsError

    serial, batched = _pair()
    sims = {"serial": serial.base_env._envs[1]._env, "batched": batched.base_env._envs[1]}
    outs = []
    for name, env in (("serial", serial), ("batched", batched)):
        torch.manual_seed(5)
        td = env.reset()
        td = env.step_mdp(env.rand_step(td))
        monkeypatch.setattr(sims[name], "step", lambda action: (_ for _ in ()).throw(PhysicsError("bad qacc")))
        out = env.rand_step(td)
        monkeypatch.undo()
        nxt = out["next"]
        assert nxt[keys.SIM_ERROR].squeeze(-1).tolist() == [False, True, False]
        assert nxt["done"][1] and nxt["truncated"][1] and not nxt["terminated"][1] and nxt[keys.REWARD][1] == 0
        assert torch.equal(nxt[keys.STATE_FACTORS][1], td[keys.STATE_FACTORS][1])  # the previous observation
        outs.append(out)
    _assert_same(*outs)
    assert batched.base_env.sim_errors == 1


@pytest.mark.parametrize("suite", ["dmc", pytest.param("metaworld", marks=pytest.mark.metaworld)])
def test_recipe_collector_with_its_policy_matches(suite):
    """The recipe's env (primer included) and DreamerV3 policy through TorchRL's Collector."""
    # env=<suite> env.max_episode_steps=15 env.batched=false|true, the default sizes, MIST on; collector.num_envs=2,
    # frames_per_batch=40, init_random_frames=40, total_frames=80
    batches = []
    for batched in (False, True):
        factory = agents.env_factory(suite, max_episode_steps=15, batched=batched)
        torch.manual_seed(0)
        parts = agents.agent(factory(num_envs=1, seed=0))
        env = factory(num_envs=2, seed=0, state_dim=parts.state_dim, belief_dim=parts.belief_dim)
        collector = agents.collector(env, parts.policy, frames_per_batch=40, total_frames=80, init_random_frames=40)
        batches.append(torch.cat(list(collector), dim=1))  # random frames, then the policy
        collector.shutdown()
    _assert_same(*batches)
    assert batches[0]["next", "done"].any()


def test_refusals():
    with pytest.raises(ValueError, match="batched=True is for suites dmc, metaworld"):
        make_env("kitchen", task="microwave", batched=True)
    with pytest.raises(ValueError, match="exclude each other"):
        make_env("dmc", task="cheetah-run", batched=True, parallel=True)


@pytest.mark.parametrize(
    "override, expected",
    [
        ("env.batched=maybe", "env.batched='maybe' is out of range: valid choices: true, false"),
    ],
)
def test_bad_switch_named_before_compute(tmp_path, override, expected):
    proc = run_recipe(tmp_path, "env=dmc", *override.split(), timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert not (tmp_path / "run").exists()  # nothing ran


@pytest.mark.parametrize("overrides", [("dmc", None, True), ("dmc", None, False), ("factored", None, True),
                                       ("factored", "pixels", True)], ids=["dmc-mist", "dmc-plain",
                                                                           "factored", "factored-pixels"])
def test_collection_policy_equals_the_module_sequence(overrides):
    """DreamerCollectionPolicy (one module) against TorchRL's TensorDictSequential of the same networks."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from mist_torchrl.world_model.dreamer import policy_sequence

    suite, task, mist = overrides  # env=<suite> env.task=<task> mist.enabled=<mist>, the default sizes
    factory = agents.env_factory(suite, task)
    parts = agents.agent(factory(num_envs=1, seed=0), mist=mist)
    reference = policy_sequence(encoder=parts.encoder, posterior=parts.posterior_net, actor=parts.actor,
                                prior=parts.prior_net, obs_key=parts.obs_key)
    # The same keys less "action_log_prob" (the collection policy does not compute it; nothing reads it).
    assert set(map(str, parts.policy.out_keys)) == set(map(str, reference.out_keys)) - {"_", "action_log_prob"}
    assert set(parts.policy.in_keys) <= set(reference.in_keys)
    env = factory(num_envs=3, seed=0, state_dim=parts.state_dim, belief_dim=parts.belief_dim)
    td = env.reset()
    for mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        for step in range(3):
            outs = []
            for policy in (reference, parts.policy):
                torch.manual_seed(step)
                with torch.no_grad(), set_exploration_type(mode):
                    outs.append(policy(td.clone()))
            assert "action_log_prob" in outs[0].keys() and "action_log_prob" not in outs[1].keys()  # noqa: SIM118
            _assert_same(outs[0].exclude("action_log_prob"), outs[1])
            td = env.step_mdp(env.step(outs[1]))


@pytest.mark.metaworld
@pytest.mark.parametrize("task", ["door-open", "assembly", "pick-place"])
def test_metaworld_state_factors_equal_the_simulators_own(task):
    """Meta-World's state factors, read from the vector its step already built, equal a fresh read."""
    env = make_env("metaworld", task=task, num_envs=1, seed=0, max_episode_steps=30)
    worker = env.base_env._envs[0]
    sim = worker._env.env.unwrapped
    n = (len(env.suite_info.factor_names) - 7)  # hand xyz + gripper + 7 per object, then the goal
    td = env.reset()
    for _ in range(70):  # crosses two resets
        fresh = np.concatenate([sim._get_curr_obs_combined_no_goal()[: 4 + n], sim._target_pos]).astype(np.float32)
        assert np.array_equal(td[keys.STATE_FACTORS][0].numpy(), fresh)
        _, td = env.step_and_maybe_reset(env.rand_action(td))
    env.close()


def _mw_pair(**kwargs):
    opts = {"task": "door-open", "num_envs": 3, "seed": 3, "max_episode_steps": 9, **kwargs}
    return make_env("metaworld", batched=False, **opts), make_env("metaworld", batched=True, **opts)


@pytest.mark.metaworld
@pytest.mark.parametrize("from_pixels", [False, True], ids=["states", "pixels"])
def test_metaworld_batched_matches_the_serial_path(from_pixels):
    serial, batched = _mw_pair(from_pixels=from_pixels)
    for env in (serial, batched):  # the same calls on both: Meta-World's reset(seed) keeps some history
        check_env_specs(env)
    for name in ("observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec", "full_state_spec"):
        assert getattr(serial, name) == getattr(batched, name), name
    assert serial.suite_info == batched.suite_info
    out = []
    for env in (serial, batched):
        env.set_seed(3)
        torch.manual_seed(1)
        out.append(env.rollout(20 if not from_pixels else 10, break_when_any_done=False))
    _assert_same(*out)
    assert out[1]["next", "done"].any() and keys.SUCCESS in out[1]["next"].keys()  # noqa: SIM118


@pytest.mark.metaworld
def test_metaworld_batched_partial_reset_and_simulator_error(monkeypatch):
    from mist_torchrl.envs.common import SimulatorInstabilityError

    serial, batched = _mw_pair()
    adapters = {"serial": serial.base_env._envs[1]._env, "batched": batched.base_env._adapters[1]}
    outs = []
    for name, env in (("serial", serial), ("batched", batched)):
        torch.manual_seed(5)
        td = env.step_mdp(env.rand_step(env.reset()))
        reset = TensorDict({"_reset": torch.tensor([[False], [True], [False]])}, [3])
        after = env.reset(reset.update(td.exclude("_reset")))
        assert torch.equal(after[keys.STATE_FACTORS][0], td[keys.STATE_FACTORS][0])
        monkeypatch.setattr(adapters[name], "step", lambda action: (_ for _ in ()).throw(SimulatorInstabilityError("x")))
        out = env.rand_step(after)
        monkeypatch.undo()
        assert out["next", keys.SIM_ERROR].squeeze(-1).tolist() == [False, True, False]
        outs.append(TensorDict({"after": after, "out": out}, [3]))
    _assert_same(*outs)


@pytest.mark.parametrize("suite, task", [("dmc", "cheetah-run"),
                                         pytest.param("metaworld", "door-open", marks=pytest.mark.metaworld)])
def test_batched_env_runs_after_a_collector_closed_it(suite, task):
    """A TorchRL collector's shutdown closes its env; the batched env keeps its simulators and runs on."""
    from torchrl.collectors import Collector

    env = make_env(suite, task=task, num_envs=2, seed=0, batched=True)
    for _ in range(2):
        collector = Collector(env, None, frames_per_batch=20, total_frames=20)
        data = next(iter(collector))
        collector.shutdown()
        assert env.is_closed
        assert data["next", keys.STATE_FACTORS].abs().sum() > 0 and data["next", keys.STATE_FACTORS].std() > 0
