import json
import subprocess
import sys

import pytest
import torch
from conftest import ROOT
from torchrl.envs.utils import check_env_specs

from mist_torchrl.envs import FactoredPOMDPEnv, SpecError, builtin_specs, load_spec, make_env
from mist_torchrl.evaluation import OraclePolicy, average_return

CHAIN_SPEC = {
    # velocity drives agent; push drives velocity (two steps from the reward: not in MIST)
    "action_dim": 1,
    "obs": {"kind": "vector", "dim": 16},
    "episode_length": 50,
    "factors": {
        "agent": {"parents": ["agent", "velocity"]},
        "velocity": {"parents": ["velocity", "push"]},
        "push": {"parents": ["push", "action:0"]},
        "goal": {"parents": ["goal"], "static": True},
        "size": {"parents": ["size"], "static": True},
        "wind": {"parents": ["wind"], "noise_std": 0.2},
        "echo": {"parents": ["wind"]},
    },
    "reward_parents": ["agent", "goal"],
    "reward": {"kind": "distance", "pairs": [["agent", "goal"]]},
    "seed": 3,
}


def test_builtin_specs_are_shipped():
    assert {"default", "pixels", "pair_reach", "pair_lamp"} <= set(builtin_specs())


@pytest.mark.parametrize("name", sorted(builtin_specs()))
def test_check_env_specs_builtin(name):
    check_env_specs(FactoredPOMDPEnv(name, num_envs=3))


def test_check_env_specs_custom_and_transformed():
    check_env_specs(FactoredPOMDPEnv(CHAIN_SPEC, num_envs=2))
    check_env_specs(make_env("factored", task="default", num_envs=2))


@pytest.mark.parametrize(
    "spec, expected",
    [
        ("default", ("agent_x", "agent_y", "goal_x", "goal_y")),
        ("pair_reach", ("agent_x", "agent_y", "goal_x", "goal_y")),
        ("pair_lamp", ("lamp", "heat")),
        ("distractors", ("agent_x", "agent_y", "goal_x", "goal_y")),
        ("chain", ("heater", "temp")),
        (CHAIN_SPEC, ("agent", "velocity", "goal")),
    ],
)
def test_mist_set(spec, expected):
    assert load_spec(spec).mist_factors == expected
    env = FactoredPOMDPEnv(spec)
    assert env.mist_factors == expected
    assert env.mist_mask.tolist() == [n in expected for n in env.factor_names]


def test_mist_set_counts_only_one_step_parents():
    spec = load_spec(CHAIN_SPEC)
    assert "push" not in spec.mist_factors  # parent of a parent
    assert "echo" not in spec.mist_factors and "wind" not in spec.mist_factors


def _perturbed(env, factors, name, delta=0.5):
    out = factors.clone()
    j = env.factor_names.index(name)
    out[:, j] = (out[:, j] + delta).clamp(-1, 1) if delta else -out[:, j]
    return out


@pytest.mark.parametrize("spec", ["default", "pair_lamp", CHAIN_SPEC])
def test_transition_depends_on_listed_parents_only(spec):
    env = FactoredPOMDPEnv(spec, num_envs=64)
    s = env.spec_
    factors = torch.rand(64, s.num_factors) * 1.2 - 0.6
    action = torch.rand(64, s.action_dim) * 2 - 1
    base = env.transition_mean(factors, action)
    for parent in s.factor_names:
        moved = env.transition_mean(_perturbed(env, factors, parent), action)
        for child in s.factors:
            j = s.index(child.name)
            changed = not torch.allclose(moved[:, j], base[:, j])
            assert changed == (parent in child.factor_parents), (parent, child.name)
    for a in range(s.action_dim):
        pushed = action.clone()
        pushed[:, a] = -pushed[:, a]
        moved = env.transition_mean(factors, pushed)
        for child in s.factors:
            j = s.index(child.name)
            assert (not torch.allclose(moved[:, j], base[:, j])) == (a in child.action_parents), (a, child.name)


@pytest.mark.parametrize("spec", ["default", "pair_lamp", CHAIN_SPEC])
def test_reward_depends_on_every_reward_parent_and_nothing_else(spec):
    env = FactoredPOMDPEnv(spec)
    s = env.spec_
    factors = torch.rand(128, s.num_factors) * 1.2 - 0.6
    base = env.reward_fn(factors)
    for name in s.factor_names:
        changed = not torch.allclose(env.reward_fn(_perturbed(env, factors, name)), base)
        assert changed == (name in s.reward_parents), name


@pytest.mark.parametrize("spec", ["default", "pixels", CHAIN_SPEC])
def test_observation_mixes_every_factor(spec):
    env = FactoredPOMDPEnv(spec)
    factors = torch.rand(16, env.spec_.num_factors) * 1.2 - 0.6
    base = env.observe(factors)
    for name in env.factor_names:
        assert not torch.allclose(env.observe(_perturbed(env, factors, name)), base), name


def test_static_factors_constant_within_episode_and_redrawn():
    env = FactoredPOMDPEnv("default", num_envs=8)
    td = env.rollout(50)
    goal = env.factor_names.index("goal_x")
    traj = td["next", "state_factors"][..., goal]
    assert torch.equal(traj, traj[:, :1].expand_as(traj))
    first = env.reset()["state_factors"][:, goal]
    second = env.reset()["state_factors"][:, goal]
    assert not torch.allclose(first, second)
    agent = env.factor_names.index("agent_x")
    assert not torch.allclose(td["next", "state_factors"][:, 0, agent], td["next", "state_factors"][:, -1, agent])


def test_ground_truth_not_in_agent_observation():
    env = FactoredPOMDPEnv("default", num_envs=2)
    td = env.reset()
    assert "state_factors" in td.keys() and env.obs_key == "observation"
    assert td["observation"].shape[-1] == 32 and td["state_factors"].shape[-1] == env.spec_.num_factors


def test_episode_truncates_at_length():
    spec = dict(CHAIN_SPEC, episode_length=7)
    env = FactoredPOMDPEnv(spec, num_envs=3)
    td = env.rollout(20, break_when_any_done=True)
    assert td.shape[-1] == 7 and td["next", "truncated"][:, -1].all() and not td["next", "terminated"].any()


def test_intervention_reset_with():
    env = FactoredPOMDPEnv("default", num_envs=5)
    td = env.reset_with({"lamp": 0.25, "goal_x": torch.linspace(-1, 1, 5)})
    f = td["state_factors"]
    assert torch.allclose(f[:, env.factor_names.index("lamp")], torch.full((5,), 0.25))
    assert torch.allclose(f[:, env.factor_names.index("goal_x")], torch.linspace(-1, 1, 5))
    # The intervened static factor then stays put.
    td["action"] = env.action_spec.rand()
    nxt = env.step(td)["next", "state_factors"]
    assert torch.allclose(nxt[:, env.factor_names.index("goal_x")], torch.linspace(-1, 1, 5))
    with pytest.raises(SpecError, match="unknown factor 'lmp'.*lamp"):
        env.reset_with({"lmp": 0.0})
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        env.reset_with({"lamp": 3.0})


def test_intervention_partial_reset_keeps_other_envs():
    env = FactoredPOMDPEnv("default", num_envs=4)
    first = env.reset()
    before = first["state_factors"].clone()
    values = torch.zeros(4, env.spec_.num_factors)
    mask = torch.zeros(4, env.spec_.num_factors, dtype=torch.bool)
    mask[:, env.factor_names.index("noise")] = True
    reset = torch.tensor([True, False, True, False])
    from tensordict import TensorDict

    td = first.clone().update(
        TensorDict({"_reset": reset.unsqueeze(-1), ("intervention", "values"): values,
                    ("intervention", "mask"): mask}, [4])
    )
    after = env.reset(td)["state_factors"]
    assert torch.equal(after[~reset], before[~reset])
    assert torch.equal(env._factors[~reset], before[~reset])
    assert (after[reset, env.factor_names.index("noise")] == 0).all()


def test_oracle_clearly_beats_random():
    env = make_env("factored", task="default", num_envs=16)
    random_return = average_return(env, None, max_steps=200, seed=1)
    oracle_return = average_return(env, OraclePolicy(env.base_env), max_steps=200, seed=1)
    assert oracle_return > random_return + 0.5 * abs(random_return)


def test_seeded_random_baseline_ignores_the_global_rng():
    env = make_env("factored", task="default", num_envs=8)
    returns = []
    for global_seed in (0, 123):  # e.g. two configs that built different networks before evaluating
        torch.manual_seed(global_seed)
        returns.append(average_return(env, None, max_steps=50, seed=7))
    assert returns[0] == returns[1]
    assert average_return(env, None, max_steps=50, seed=8) != returns[0]  # the seed still matters
    torch.manual_seed(5)
    before = torch.rand(1)
    torch.manual_seed(5)
    average_return(env, None, max_steps=5, seed=7)
    assert torch.equal(torch.rand(1), before)  # and the global stream is left where it was


def test_pixels_variant():
    env = FactoredPOMDPEnv("pixels", num_envs=2)
    td = env.rollout(2)
    assert td["next", "pixels"].shape == (2, 2, 3, 64, 64) and td["next", "pixels"].dtype == torch.uint8
    assert td["next", "pixels"].float().std() > 1


def test_seeds_reproduce():
    def run(seed):
        torch.manual_seed(0)  # random actions come from the global RNG
        return FactoredPOMDPEnv("default", num_envs=3, seed=seed).rollout(20)["next", "observation"]

    assert torch.equal(run(5), run(5))
    assert not torch.equal(run(5), run(6))


def test_spec_loads_from_yaml_path(tmp_path):
    import yaml

    path = tmp_path / "chain.yaml"
    path.write_text(yaml.safe_dump(CHAIN_SPEC, sort_keys=False))
    assert load_spec(str(path)).mist_factors == ("agent", "velocity", "goal")


def _mutate(**changes):
    spec = json.loads(json.dumps(CHAIN_SPEC))
    for path, value in changes.items():
        node = spec
        *parents, leaf = path.split("__")
        for p in parents:
            node = node[p]
        if value is KeyError:
            del node[leaf]
        else:
            node[leaf] = value
    return spec


@pytest.mark.parametrize(
    "spec, field",
    [
        (_mutate(factors__agent__parents=["agent", "velocty"]), "factors.agent.parents[1]"),
        (_mutate(factors__agent__parents=["agent", "action:3"]), "factors.agent.parents[1]"),
        (_mutate(reward_parents=[]), "reward_parents"),
        (_mutate(reward_parents=["agent", "gaol"]), "reward_parents[1]"),
        (_mutate(action_dim="two"), "action_dim"),
        (_mutate(action_dim=0), "action_dim"),
        (_mutate(episode_length=-1), "episode_length"),
        (_mutate(obs={"kind": "voxels"}), "obs.kind"),
        (_mutate(obs={"kind": "vector", "dim": 0}), "obs.dim"),
        (_mutate(obs={"kind": "pixels", "size": 4}), "obs.size"),
        (_mutate(factors__wind__noise_std=-0.1), "factors.wind.noise_std"),
        (_mutate(factors__goal__parents=["goal", "action:0"]), "factors.goal.parents"),
        (_mutate(factors__goal__static="yes"), "factors.goal.static"),
        (_mutate(factors__agent__init=[0.5, -0.5]), "factors.agent.init"),
        (_mutate(factors__agent__colour="red"), "factors.agent.colour"),
        (_mutate(factors={}), "factors"),
        (_mutate(reward={"kind": "exp"}), "reward.kind"),
        (_mutate(reward={"kind": "distance", "pairs": [["agent", "wind"]]}), "reward.pairs[0]"),
        (_mutate(reward={"kind": "distance", "pairs": [["agent", "agent"]]}), "reward.pairs[0]"),
        (_mutate(reward_parents=["agent", "goal", "size"]), "reward.pairs"),
        (_mutate(obs=KeyError), "obs"),
        (_mutate(colour=1), "colour"),
    ],
)
def test_malformed_spec_names_field(spec, field):
    with pytest.raises(SpecError) as err:
        FactoredPOMDPEnv(spec)
    message = str(err.value)
    assert f"'{field}'" in message and "\n" not in message


def test_unknown_builtin_or_path_lists_choices():
    with pytest.raises(SpecError, match="built-in specs: .*default"):
        load_spec("no_such_spec")
    with pytest.raises(ValueError, match="valid suites: factored"):
        make_env("atari")
    with pytest.raises(ValueError, match="valid tasks: .*default"):
        make_env("factored", task="nope")


def test_throughput_benchmark_prints_json():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "env_throughput.py"), "--num-envs", "256", "--steps", "10",
         "--repeats", "2"],
        capture_output=True, text=True, check=True, timeout=120,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["num_envs"] == 256 and result["steps_per_s"] > 0


VELOCITY_SPEC = {  # the action moves a velocity, the velocity moves the position the reward reads
    "action_dim": 1, "obs": {"kind": "vector", "dim": 8}, "episode_length": 200,
    "factors": {"pos": {"parents": ["pos", "vel"]}, "vel": {"parents": ["vel", "action:0"]},
                "goal": {"parents": ["goal"], "static": True, "init": [-0.8, 0.8]}},
    "reward_parents": ["pos", "goal"], "reward": {"kind": "distance", "pairs": [["pos", "goal"]]}, "seed": 0,
}


@pytest.mark.parametrize("spec", ["chain", VELOCITY_SPEC], ids=["chain", "velocity"])
def test_oracle_plans_through_intermediate_factors(spec):
    """Where the action reaches the reward only through another factor, the oracle plans over the path: it
    beats random by a wide margin, and the greedy one-step lookahead it replaces (which acts blindly there)."""
    from tensordict.nn import TensorDictModule

    env = FactoredPOMDPEnv(spec, num_envs=8)
    assert env.action_reward_depth() == 2
    oracle = float(average_return(env, OraclePolicy(env), max_steps=200, seed=3))
    random_ = float(average_return(env, None, max_steps=200, seed=3))

    def greedy_action(factors):  # the previous oracle: best next reward over a 9-point action grid
        grid = torch.linspace(-1, 1, 9)[:, None]
        nxt = env.transition_mean(factors[:, None].expand(-1, 9, -1), grid.expand(factors.shape[0], 9, 1))
        return grid[env.reward_fn(nxt).squeeze(-1).argmax(-1)]

    greedy = TensorDictModule(greedy_action, in_keys=["state_factors"], out_keys=["action"])
    one_step = float(average_return(env, greedy, max_steps=200, seed=3))
    assert oracle > 0.35 * random_, (oracle, random_)  # random is about -160 to -180 here
    assert oracle > one_step + 0.25 * abs(one_step), (oracle, one_step)
