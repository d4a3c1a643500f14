"""Task sequences of the factored POMDP: ``draws: per_name`` keeps a factor's dynamics and look across specs,
``draws: joint`` keeps every existing spec's maps, and :func:`sequence_specs` checks that the tasks fit one agent."""

import copy
import itertools
import math
import pickle

import pytest
import torch

from mist_torchrl.envs import (
    SEQUENCES,
    EnvFactory,
    FactoredPOMDPEnv,
    SpecError,
    builtin_specs,
    load_spec,
    sequence_factories,
    sequence_specs,
    spec_dict,
)
from mist_torchrl.evaluation import OraclePolicy, average_return

BASE = {
    "action_dim": 2,
    "obs": {"kind": "vector", "dim": 16},
    "episode_length": 50,
    "factors": {
        "agent": {"parents": ["agent", "action:0"]},
        "goal": {"parents": ["goal"], "static": True},
        "lamp": {"parents": ["lamp", "agent", "action:1"]},
        "noise": {"parents": ["noise"], "noise_std": 0.1},
    },
    "reward_parents": ["agent", "goal"],
    "reward": {"kind": "distance", "pairs": [["agent", "goal"]]},
    "seed": 4,
}


def _with_box(base, *, lamp_reads_box=False):
    """``base`` plus a new factor ``box`` (inserted first, so every joint draw after it shifts)."""
    spec = copy.deepcopy(base)
    spec["factors"] = {"box": {"parents": ["box", "agent", "action:1"]}, **spec["factors"]}
    if lamp_reads_box:
        spec["factors"]["lamp"]["parents"] = ["lamp", "agent", "box", "action:1"]
    return spec


def _per_name(spec):
    return {**spec, "draws": "per_name"}


def _reference_joint_maps(spec):
    """The draws of the factored env as written before ``draws`` existed (one generator over the factor list),
    kept here verbatim as the hard reference that ``draws: joint`` must reproduce bit for bit."""
    g = torch.Generator().manual_seed(spec.seed)
    F, A = spec.num_factors, spec.action_dim

    def signed(*shape):
        magnitude = torch.rand(*shape, generator=g) + 0.5
        sign = torch.where(torch.rand(*shape, generator=g) < 0.5, -1.0, 1.0)
        return magnitude * sign

    weights = torch.zeros(F + A, F)
    for j, f in enumerate(spec.factors):
        for p in f.factor_parents:
            i = spec.index(p)
            if i != j:
                weights[i, j] = signed(1).item()
        for a in f.action_parents:
            weights[F + a, j] = signed(1).item()
    maps = {"weights": weights}
    if spec.reward_kind == "target":
        targets = torch.rand(len(spec.reward_parents), generator=g) - 0.5
        for k, name in enumerate(spec.reward_parents):
            if name in spec.reward_targets:
                targets[k] = spec.reward_targets[name]
        maps["targets"] = targets
    if spec.obs_kind == "vector":
        maps["obs_w1"] = torch.randn(F, 64, generator=g) * (2.0 / math.sqrt(F))
        maps["obs_b1"] = torch.randn(64, generator=g) * 0.5
        maps["obs_w2"] = torch.randn(64, spec.obs_dim, generator=g) / math.sqrt(64)
    else:
        maps["track_start"] = torch.rand(F, 2, generator=g) * 0.8 + 0.1
        maps["track_end"] = torch.rand(F, 2, generator=g) * 0.8 + 0.1
        maps["colour"] = torch.rand(F, 3, generator=g) * 0.7 + 0.3
    return maps


JOINT_SPECS = sorted(n for n in builtin_specs() if load_spec(n).draws == "joint")


@pytest.mark.parametrize("name", JOINT_SPECS)
def test_joint_draws_match_the_reference(name):
    spec = load_spec(name)
    assert spec.draws == "joint"
    maps = FactoredPOMDPEnv(spec)._maps
    for key, expected in _reference_joint_maps(spec).items():
        assert torch.equal(maps[key], expected), (name, key)


def _shared_inputs(small, big, n=32, new_value=0.0):
    """Random factors of ``small`` and the same values in ``big``'s order, its new factors at ``new_value``."""
    g = torch.Generator().manual_seed(0)
    values = torch.rand(n, small.num_factors, generator=g) * 1.6 - 0.8
    action = torch.rand(n, small.action_dim, generator=g) * 2 - 1
    wide = torch.full((n, big.num_factors), new_value)
    for j, name in enumerate(small.factor_names):
        wide[:, big.index(name)] = values[:, j]
    return values, wide, action


@pytest.mark.parametrize("lamp_reads_box", [False, True])
def test_per_name_keeps_shared_dynamics(lamp_reads_box):
    small = FactoredPOMDPEnv(_per_name(BASE))
    big = FactoredPOMDPEnv(_per_name(_with_box(BASE, lamp_reads_box=lamp_reads_box)))
    values, wide, action = _shared_inputs(small.spec_, big.spec_)  # box = 0: no drive through a box parent
    narrow_next = small.transition_mean(values, action)
    wide_next = big.transition_mean(wide, action)
    for j, name in enumerate(small.factor_names):
        assert torch.equal(narrow_next[:, j], wide_next[:, big.spec_.index(name)]), name
    small_rows = [*small.factor_names, *(f"action:{a}" for a in range(2))]
    big_rows = [*big.factor_names, *(f"action:{a}" for a in range(2))]
    for parent in small_rows:  # every weight between names both specs have, though the box shifted every index
        for child in small.factor_names:
            w_small = small._maps["weights"][small_rows.index(parent), small.spec_.index(child)]
            w_big = big._maps["weights"][big_rows.index(parent), big.spec_.index(child)]
            assert w_small == w_big, (parent, child)


def test_per_name_keeps_shared_observation_and_joint_does_not():
    """A new factor at 0 leaves a per_name vector observation unchanged; under joint every row shifts."""
    for draws, same in (("per_name", True), ("joint", False)):
        small = FactoredPOMDPEnv({**BASE, "draws": draws})
        big = FactoredPOMDPEnv({**_with_box(BASE), "draws": draws})
        values, wide, _ = _shared_inputs(small.spec_, big.spec_)
        assert torch.allclose(small.observe(values), big.observe(wide), atol=1e-6) == same, draws
    # a per_name observation depends on the new factor once it is not 0
    _, moved, _ = _shared_inputs(small.spec_, big.spec_, new_value=0.5)
    assert not torch.allclose(big.observe(moved), big.observe(wide))


def test_per_name_obs_scale_does_not_depend_on_the_factor_count():
    small = FactoredPOMDPEnv(_per_name(BASE))._maps["obs_w1"]
    big_env = FactoredPOMDPEnv(_per_name(_with_box(BASE)))
    big = big_env._maps["obs_w1"]
    for j, name in enumerate(load_spec(BASE).factor_names):
        assert torch.equal(small[j], big[big_env.spec_.index(name)]), name
    assert abs(float(big.std()) - 2.0 / math.sqrt(8)) < 0.1


def test_per_name_pixels_keep_tracks_and_colours():
    pixels = {**BASE, "obs": {"kind": "pixels", "size": 16}, "draws": "per_name"}
    small = FactoredPOMDPEnv(pixels)
    big = FactoredPOMDPEnv({**_with_box(BASE), "obs": {"kind": "pixels", "size": 16}, "draws": "per_name"})
    for key in ("track_start", "track_end", "colour"):
        for j, name in enumerate(small.factor_names):
            assert torch.equal(small._maps[key][j], big._maps[key][big.spec_.index(name)]), (key, name)


def test_per_name_targets_are_drawn_by_name():
    target = {**BASE, "reward_parents": ["agent", "lamp"], "reward": {"kind": "target"}, "draws": "per_name"}
    swapped = {**target, "reward_parents": ["lamp", "agent"]}
    a, b = FactoredPOMDPEnv(target)._maps["targets"], FactoredPOMDPEnv(swapped)._maps["targets"]
    assert torch.equal(a, b.flip(0))


def test_draws_field_is_checked_and_round_trips():
    with pytest.raises(SpecError, match="'draws'.*valid values: joint, per_name"):
        load_spec({**BASE, "draws": "names"})
    for name in builtin_specs():
        spec = load_spec(name)
        assert load_spec(spec_dict(spec)) == spec, name


def test_sequence_specs_share_seed_and_draws():
    specs = sequence_specs(["default", {**spec_dict(load_spec("seq_move_1")), "seed": 9}])
    assert [s.draws for s in specs] == ["per_name", "per_name"] and [s.seed for s in specs] == [0, 0]
    assert load_spec("default").draws == "joint"  # the built-in spec itself is left alone


@pytest.mark.parametrize(
    "change, words",
    [
        ({"obs": {"kind": "vector", "dim": 8}}, "task[1] 'other' has obs.dim 8 but task[0] 'custom' has 16"),
        ({"obs": {"kind": "pixels", "size": 16}},
         "task[1] 'other' has obs.kind pixels but task[0] 'custom' has vector"),
        ({"action_dim": 3}, "task[1] 'other' has action_dim 3 but task[0] 'custom' has 2"),
        ({"episode_length": 60}, "task[1] 'other' has episode_length 60 but task[0] 'custom' has 50"),
    ],
)
def test_sequence_specs_names_a_task_that_does_not_fit_one_agent(change, words):
    with pytest.raises(SpecError) as err:
        sequence_specs([BASE, {**BASE, **change, "name": "other"}])
    assert words in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    "field, value, shown",
    [("static", True, "True"), ("init", [-0.5, 0.5], "(-0.5, 0.5)"), ("noise_std", 0.2, "0.2"), ("step", 0.3, "0.3"),
     ("observed", False, "False")],
)
def test_sequence_specs_names_a_shared_factor_that_changed(field, value, shown):
    other = copy.deepcopy(BASE)
    other["name"] = "other"
    other["factors"]["noise"][field] = value
    with pytest.raises(SpecError) as err:
        sequence_specs([BASE, other])
    message = str(err.value)
    assert f"factor 'noise' has {field} " in message
    assert f"in task[0] 'custom' but {shown} in task[1] 'other'" in message


def test_sequence_specs_parents_may_differ_only_by_factors_one_task_lacks():
    sequence_specs([BASE, _with_box(BASE, lamp_reads_box=True)])  # box is new: allowed
    rewired = copy.deepcopy(BASE)
    rewired["factors"]["lamp"]["parents"] = ["lamp", "action:1"]  # drops agent, which both tasks have
    with pytest.raises(SpecError, match=r"factor 'lamp' has parents \['agent', 'lamp', 'action:1'\] in task\[0\]"):
        sequence_specs([BASE, rewired])


def test_sequence_specs_rejects_unknown_names():
    with pytest.raises(SpecError, match="shipped sequences: pair, object, move"):
        sequence_specs("objects")
    with pytest.raises(SpecError, match="non-empty list"):
        sequence_specs([])


EXPECTED_MIST = {
    "pair": [("agent_x", "agent_y", "goal_x", "goal_y"), ("lamp", "heat")],
    "object": [("agent_x", "agent_y", "goal_x", "goal_y"), ("agent_x", "agent_y", "goal_x", "goal_y", "box_x", "box_y"),
               ("agent_x", "agent_y", "lamp", "box_x", "box_y")],
    "move": [("agent_x", "agent_y", "goal_x", "goal_y"), ("hand_x", "hand_y", "goal_x", "goal_y"),
             ("hand_x", "hand_y", "beacon_x", "beacon_y")],
}


@pytest.mark.parametrize("name", sorted(SEQUENCES))
def test_shipped_sequences_load_and_state_their_mist_sets(name):
    specs = sequence_specs(name)
    assert [s.name for s in specs] == list(SEQUENCES[name])
    assert [s.mist_factors for s in specs] == EXPECTED_MIST[name]
    for spec in specs:  # the header comment states the true MIST set
        lines = builtin_specs()[spec.name].read_text().splitlines()
        header = " ".join(line.lstrip("# ") for line in lines if line.startswith("#"))
        stated = header.split("True MIST set:")[1].split(".")[0]
        assert tuple(n.strip() for n in stated.split(",")) == spec.mist_factors, spec.name
    if name != "pair":  # later tasks add factors, an earlier distractor joins the reward, the reward parents move
        first, *later = specs
        assert any(set(s.factor_names) - set(first.factor_names) for s in later)
        assert any(set(a.reward_parents) != set(b.reward_parents) for a, b in itertools.pairwise(specs))
        assert any(set(s.reward_parents) & (set(first.factor_names) - set(first.mist_factors)) for s in later)


SEQUENCE_TASKS = [(seq, i) for seq in sorted(SEQUENCES) for i in range(len(SEQUENCES[seq]))]


@pytest.mark.parametrize("seq, i", SEQUENCE_TASKS, ids=[f"{s}-{i}" for s, i in SEQUENCE_TASKS])
def test_sequence_task_builds_through_the_factory_and_its_oracle_beats_random(seq, i):
    factory = pickle.loads(pickle.dumps(sequence_factories(seq)[i]))  # collector workers get a pickled copy
    assert isinstance(factory, EnvFactory) and factory.spec.draws == "per_name"
    env = factory(num_envs=8, seed=0)
    assert env.suite_info.task == SEQUENCES[seq][i]
    assert env.suite_info.mist_factors == EXPECTED_MIST[seq][i]
    random_return = average_return(env, None, max_steps=100, seed=1)
    oracle_return = average_return(env, OraclePolicy(env.base_env), max_steps=100, seed=1)
    assert oracle_return > random_return + 0.5 * abs(random_return), (random_return, oracle_return)


def test_a_factor_looks_the_same_across_a_shipped_sequence():
    """Across seq_object_1 -> seq_object_2 the shared factors keep their transition weights and observation rows."""
    first, second = (FactoredPOMDPEnv(s) for s in sequence_specs("object")[:2])
    values, wide, action = _shared_inputs(first.spec_, second.spec_)
    assert torch.allclose(first.observe(values), second.observe(wide), atol=1e-6)
    narrow_next, wide_next = first.transition_mean(values, action), second.transition_mean(wide, action)
    for j, name in enumerate(first.factor_names):
        assert torch.equal(narrow_next[:, j], wide_next[:, second.spec_.index(name)]), name
