"""The reward statistic (what the task needs a latent to hold) and the probes of what the actor reads."""


import pytest
import torch
from tensordict import TensorDict

from mist_torchrl import keys
from mist_torchrl.envs import make_env
from mist_torchrl.envs.make import add_recurrent_primer
from mist_torchrl.envs.spec import SpecError, load_spec, statistic_names, statistic_values
from mist_torchrl.evaluation import report as report_module
from mist_torchrl.evaluation.report import STATISTIC_NOTE, actor_inputs, statistic_probes, structure_report
from mist_torchrl.policies.mist_state import MistStateTransform
from mist_torchrl.world_model.dreamer import DreamerActorNet

NAMES = ("agent_x", "agent_y", "goal_x", "goal_y", "lamp")


def _spec(reward, **extra) -> dict:
    factors = {"agent_x": {"parents": ["agent_x", "action:0"]}, "agent_y": {"parents": ["agent_y", "action:1"]},
               "goal_x": {"parents": ["goal_x"], "static": True}, "goal_y": {"parents": ["goal_y"], "static": True},
               "lamp": {"parents": ["lamp", "action:0"]}}
    parents = ["agent_x", "agent_y", "goal_x", "goal_y"] if reward["kind"] == "distance" else ["agent_x", "agent_y"]
    return {"action_dim": 2, "obs": {"kind": "vector", "dim": 16}, "episode_length": 10, "factors": factors,
            "reward_parents": parents, "reward": reward, **extra}


DISTANCE = {"kind": "distance", "pairs": [["agent_x", "goal_x"], ["agent_y", "goal_y"]]}
TARGET = {"kind": "target", "targets": {"agent_x": 0.5}}  # agent_y: a target drawn from the spec seed
# rows: two configurations of (agent_x, agent_y, goal_x, goal_y, lamp)
FACTORS = torch.tensor([[0.5, -0.25, 0.125, 0.75, 0.9], [-1.0, 0.5, 0.25, -0.5, -0.3]])


def test_a_distance_specs_statistic_is_its_pair_differences():
    spec = load_spec(_spec(DISTANCE))
    assert spec.reward_statistic == (("agent_x", "goal_x"), ("agent_y", "goal_y"))
    assert statistic_names(spec.reward_statistic) == ("agent_x-goal_x", "agent_y-goal_y")
    values = statistic_values(spec.reward_statistic, NAMES, FACTORS)
    assert torch.equal(values, torch.tensor([[0.375, -1.0], [-1.25, 1.0]]))  # a - b, exact in binary
    assert statistic_names(load_spec("default").reward_statistic) == ("agent_x-goal_x", "agent_y-goal_y")


def test_a_target_specs_statistic_is_its_target_factors():
    spec = load_spec(_spec(TARGET))
    assert spec.reward_statistic == (("agent_x", None), ("agent_y", None))
    assert statistic_names(spec.reward_statistic) == ("agent_x", "agent_y")
    assert torch.equal(statistic_values(spec.reward_statistic, NAMES, FACTORS), FACTORS[:, :2])
    assert statistic_names(load_spec("dial").reward_statistic) == ("dial",)


def test_a_specs_own_statistic_overrides_the_default_and_reaches_the_env():
    spec = load_spec(_spec(DISTANCE, reward_statistic=[["goal_x", "agent_x"], "lamp"]))
    assert statistic_names(spec.reward_statistic) == ("goal_x-agent_x", "lamp")
    assert torch.equal(statistic_values(spec.reward_statistic, NAMES, FACTORS),
                       torch.tensor([[-0.375, 0.9], [1.25, -0.3]]))
    env = make_env("factored", spec=_spec(DISTANCE, reward_statistic=[["goal_x", "agent_x"], "lamp"]), num_envs=1)
    assert env.suite_info.reward_statistic == (("goal_x", "agent_x"), ("lamp", None))
    assert make_env("factored", task="default", num_envs=1).suite_info.reward_statistic == (
        ("agent_x", "goal_x"), ("agent_y", "goal_y"))


@pytest.mark.parametrize("value, field, message", [
    (["agent_x", "speed"], "reward_statistic[1]",
     "unknown factor 'speed'; valid factors: agent_x, agent_y, goal_x, goal_y, lamp"),
    ([["agent_x", "goalx"]], "reward_statistic[0]", "unknown factor 'goalx'; valid factors: agent_x, agent_y"),
    ("agent_x", "reward_statistic", "expected a non-empty list"),
    ([], "reward_statistic", "expected a non-empty list"),
    ([3], "reward_statistic[0]", "expected a factor name or a [factor, factor] pair"),
    ([["agent_x", "goal_x", "lamp"]], "reward_statistic[0]", "expected a factor name or a [factor, factor] pair"),
    ([["lamp", "lamp"]], "reward_statistic[0]", "expected two different factor names"),
    (["lamp", "lamp"], "reward_statistic[1]", "duplicate entry"),
])
def test_a_bad_statistic_field_fails_naming_it(value, field, message):
    with pytest.raises(SpecError) as err:
        load_spec(_spec(DISTANCE, reward_statistic=value))
    text = str(err.value)
    assert f"invalid factored spec field '{field}'" in text and message in text and "\n" not in text


def _episodes(num: int = 40, steps: int = 50, seed: int = 0):
    """Synthetic probe data: ``num`` episodes of ``steps`` steps of (agent_x, agent_y, goal_x, goal_y, lamp), the goals
    constant within an episode, the rest random walks; and the episode of each step."""
    g = torch.Generator().manual_seed(seed)
    walk = (0.1 * torch.randn(num, steps, 3, generator=g)).cumsum(1).clamp(-1, 1)
    goals = (2 * torch.rand(num, 1, 2, generator=g) - 1).expand(num, steps, 2)
    factors = torch.cat([walk[..., :2], goals, walk[..., 2:]], -1).reshape(-1, 5)
    return factors, torch.arange(num).repeat_interleave(steps)


def test_statistic_r2_is_high_from_features_holding_the_difference_and_low_from_an_unrelated_factor():
    factors, episode = _episodes()
    g = torch.Generator().manual_seed(1)
    noise = torch.randn(factors.shape[0], 6, generator=g)  # uninformative coordinates next to the signal
    terms = load_spec("default").reward_statistic
    diff = statistic_values(terms, NAMES, factors)
    holds_it = torch.cat([diff + 0.01 * torch.randn(diff.shape, generator=g), noise], -1)
    unrelated = torch.cat([factors[:, 4:5], noise], -1)  # lamp only
    out = statistic_probes(terms, NAMES, factors, actor=unrelated, full=holds_it, groups=episode)
    assert set(out["statistic_r2"]) == {"agent_x-goal_x", "agent_y-goal_y"} and out["statistic_note"] is None
    assert all(r2 > 0.9 for r2 in out["statistic_r2_full"].values()), out
    assert all(r2 < 0.3 for r2 in out["statistic_r2"].values()), out
    # Either factor of a pair alone does not give its difference: the statistic is not the factor R^2 in disguise.
    goals_only = statistic_probes(terms, NAMES, factors, actor=factors[:, 2:4], full=factors[:, 2:4], groups=episode)
    assert all(r2 < 0.9 for r2 in goals_only["statistic_r2"].values()), goals_only


def test_a_suite_without_a_known_statistic_gives_null_with_a_note():
    factors, episode = _episodes(num=4, steps=5)
    out = statistic_probes(None, NAMES, factors, actor=factors, full=factors, groups=episode)
    assert out == {"statistic_r2": None, "statistic_r2_full": None, "statistic_note": STATISTIC_NOTE}


def _agent(structure=True):
    from test_mist_state import _agent

    parts = _agent(structure)
    if structure:  # a magnitude that is not the identity, as a trained mask's is
        with torch.no_grad():
            parts.structure.mask.r_mag.copy_(torch.linspace(-0.5, 0.5, 32))
            parts.structure.mask.b_mag.copy_(torch.linspace(0.2, -0.2, 32))
    return parts


def _inputs_of(net, run):
    """What ``net`` receives as its positional inputs while ``run()`` runs, one ``cat`` per call."""
    seen = []
    handle = net.register_forward_pre_hook(lambda _m, args: seen.append(torch.cat(args, -1).detach().clone()))
    try:
        run()
    finally:
        handle.remove()
    return seen


@pytest.mark.parametrize("structure", [True, False])
def test_actor_inputs_are_what_the_actor_and_the_value_networks_receive(structure):
    parts = _agent(structure)
    g = torch.Generator().manual_seed(2)
    state = torch.nn.functional.one_hot(torch.randint(4, (64, 4), generator=g), 4).float().flatten(-2)
    belief = torch.randn(64, 16, generator=g)
    features = actor_inputs(parts, state, belief)
    td = TensorDict({keys.STATE: state, keys.BELIEF: belief}, [64])
    actor_net = next(m.module for m in parts.actor.module if isinstance(getattr(m, "module", None), DreamerActorNet))
    value_net = list(parts.value.module)[-2].module
    with torch.no_grad():
        (actor_seen,) = _inputs_of(actor_net, lambda: parts.actor(td.clone()))
        (value_seen,) = _inputs_of(value_net, lambda: parts.value(td.clone()))
    assert torch.equal(features, actor_seen) and torch.equal(features, value_seen)
    if structure:  # the MIST states the transform hands a downstream policy, and not the gated latent alone
        assert torch.equal(features, MistStateTransform(parts)._features(state, belief))
        gate = parts.structure.masked(state, belief)[1]
        assert 0 < gate.mean() < 1 and not torch.allclose(features, gate * torch.cat([state, belief], -1))
    else:
        assert torch.equal(features, torch.cat([state, belief], -1))


def test_the_report_probes_what_the_actor_read_in_its_probe_episodes(monkeypatch):
    """``factor_r2_masked`` and ``statistic_r2`` are fitted on exactly the inputs the actor network received while
    the probe episodes were collected; ``statistic_r2_full`` on the full latent, as ``factor_r2_full``."""
    parts = _agent()
    calls = []

    def fake_probe(features, targets, *, names, seed, groups, steps):  # the call's index stands in for every R^2
        calls.append((features.clone(), targets.clone(), list(names)))
        return {n: float(len(calls) - 1) for n in names}

    monkeypatch.setattr(report_module, "probe_r2", fake_probe)
    episodes, steps = 3, 6
    spec = {**_spec(DISTANCE), "obs": {"kind": "vector", "dim": 32}, "episode_length": steps}

    def make_probe_env(n):
        return add_recurrent_primer(make_env("factored", spec=spec, num_envs=n, seed=4), state_dim=16, belief_dim=16)

    actor_net = next(m.module for m in parts.actor.module if isinstance(getattr(m, "module", None), DreamerActorNet))
    out = {}
    seen = _inputs_of(actor_net, lambda: out.update(structure_report(parts, make_probe_env, episodes=episodes,
                                                                     per_round=episodes, steps=steps)))
    read = torch.stack(seen, 1).reshape(episodes * steps, -1)  # [T][E, D] -> episode-major, as the report's rows
    masked_call = calls[int(out["factor_r2_masked"]["agent_x"])]
    assert masked_call[2] == list(NAMES) and torch.equal(masked_call[0], read)
    stat_call, stat_full_call = (calls[int(out[k]["agent_x-goal_x"])] for k in ("statistic_r2", "statistic_r2_full"))
    assert stat_call[2] == ["agent_x-goal_x", "agent_y-goal_y"] and torch.equal(stat_call[0], read)
    assert torch.equal(stat_full_call[0], calls[int(out["factor_r2_full"]["agent_x"])][0])
    factors = masked_call[1]
    assert torch.equal(stat_call[1], factors[:, [0, 1]] - factors[:, [2, 3]])


# The recipe's result JSON and summary with the statistic: tests/test_recipe.py's MIST debug-run test (factored) and
# tests/test_suite_recipes.py's _check (a simulator suite: null with the note). They run the recipe, not its modules.
