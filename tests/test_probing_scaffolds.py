"""Hidden factors in the factored spec (``observed: false`` + ``reveal``) and the probing scaffolds
``probe_mass`` / ``probe_switch``: random actions must not reveal the hidden factor, the revealing action
sequence must (probes on the raw observations)."""

import json

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mist_torchrl import keys
from mist_torchrl.envs import FactoredPOMDPEnv, SpecError, load_spec
from mist_torchrl.evaluation.probes import probe_r2

HIDDEN_SPEC = {
    "action_dim": 2,
    "obs": {"kind": "vector", "dim": 16},
    "episode_length": 50,
    "factors": {
        "agent": {"parents": ["agent", "action:0"]},
        "switch": {"parents": ["switch", "action:1"]},
        "secret": {"parents": ["secret"], "static": True, "observed": False,
                   "reveal": {"switch": [0.5, 1.0], "action:0": [0.0, 1.0]}},
        "ghost": {"parents": ["ghost"], "static": True, "observed": False},
    },
    "reward_parents": ["agent"],
    "seed": 1,
}


def _with(**factor_fields):
    spec = json.loads(json.dumps(HIDDEN_SPEC))
    for name, fields in factor_fields.items():
        spec["factors"][name].update(fields)
    return spec


@pytest.mark.parametrize("name", ["probe_mass", "probe_switch"])
def test_scaffolds_pass_check_env_specs(name):
    check_env_specs(FactoredPOMDPEnv(name, num_envs=3))


def test_hidden_fields_parse_and_default_to_observed():
    spec = load_spec(HIDDEN_SPEC)
    assert spec.hidden_factors == ("secret", "ghost")
    assert spec.factors[2].reveal == (("switch", 0.5, 1.0), ("action:0", 0.0, 1.0))
    assert load_spec("default").hidden_factors == ()
    assert all(f.observed and f.reveal == () for f in load_spec("default").factors)
    assert load_spec("probe_mass").hidden_factors == ("mass_a", "mass_b")
    assert load_spec("probe_switch").hidden_factors == ("wiring",)


@pytest.mark.parametrize("fields, field", [
    ({"secret": {"observed": "no"}}, "factors.secret.observed"),
    ({"agent": {"reveal": {"switch": [0.0, 1.0]}}}, "factors.agent.reveal"),
    ({"secret": {"reveal": {"swtich": [0.0, 1.0]}}}, "factors.secret.reveal.swtich"),
    ({"secret": {"reveal": {"secret": [0.0, 1.0]}}}, "factors.secret.reveal.secret"),
    ({"secret": {"reveal": {"action:2": [0.0, 1.0]}}}, "factors.secret.reveal.action:2"),
    ({"secret": {"reveal": {"switch": [0.9, 0.1]}}}, "factors.secret.reveal.switch"),
    ({"secret": {"reveal": {"switch": [0.0, 2.0]}}}, "factors.secret.reveal.switch"),
    ({"secret": {"reveal": {"switch": 0.5}}}, "factors.secret.reveal.switch"),
    ({"secret": {"reveal": {"switch": ["lo", 1.0]}}}, "factors.secret.reveal.switch[0]"),
    ({"secret": {"reveal": {}}}, "factors.secret.reveal"),
    ({"secret": {"reveal": [["switch", 0.0, 1.0]]}}, "factors.secret.reveal"),
])
def test_malformed_hidden_fields_name_the_field(fields, field):
    with pytest.raises(SpecError) as err:
        load_spec(_with(**fields))
    assert f"'{field}'" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("kind", ["vector", "pixels"])
def test_hidden_factor_shows_only_while_its_conditions_hold(kind):
    spec = HIDDEN_SPEC if kind == "vector" else {**HIDDEN_SPEC, "obs": {"kind": "pixels", "size": 16}}
    env = FactoredPOMDPEnv(spec)
    i = {n: env.factor_names.index(n) for n in env.factor_names}
    factors = torch.rand(32, 4) * 1.6 - 0.8
    other = factors.clone()
    other[:, i["secret"]] = -other[:, i["secret"]]
    other[:, i["ghost"]] = -other[:, i["ghost"]]
    hidden, opened = factors.clone(), other.clone()
    hidden[:, i["switch"]] = opened[:, i["switch"]] = 0.2  # below the reveal interval
    push = torch.tensor([[0.5, 0.0]]).expand(32, 2)
    # switch down: neither the secret nor the ghost (never revealed) changes the observation
    assert torch.equal(env.observe(hidden, push), env.observe(_swap(hidden, other, i), push))
    hidden[:, i["switch"]] = 0.7
    up = _swap(hidden, other, i)
    assert not torch.allclose(env.observe(hidden, push), env.observe(up, push))  # switch up, action:0 >= 0
    assert torch.equal(env.observe(hidden, -push), env.observe(up, -push))  # action condition fails
    assert torch.equal(env.observe(hidden), env.observe(up))  # at reset no action condition holds
    shown = env.revealed(hidden, push)
    assert shown[:, [i["agent"], i["switch"], i["secret"]]].all() and not shown[:, i["ghost"]].any()
    ghost_only = hidden.clone()
    ghost_only[:, i["ghost"]] = -ghost_only[:, i["ghost"]]
    assert torch.equal(env.observe(hidden, push), env.observe(ghost_only, push))


def _swap(base, other, i):
    out = base.clone()
    out[:, i["secret"]] = other[:, i["secret"]]
    out[:, i["ghost"]] = other[:, i["ghost"]]
    return out


def test_step_observation_uses_the_steps_action():
    env = FactoredPOMDPEnv(_with(secret={"reveal": {"action:0": [0.5, 1.0]}}), num_envs=64, seed=0)
    j = env.factor_names.index("secret")
    td = env.reset_with({"secret": torch.linspace(-1, 1, 64)})
    assert not env.revealed(td[keys.STATE_FACTORS])[:, j].any()
    action = torch.zeros(64, 2)
    action[:32, 0] = 1.0  # the first half reveals
    out = env.step(td.set(keys.ACTION, action))["next"]
    assert torch.equal(env.revealed(out[keys.STATE_FACTORS], action)[:, j], torch.arange(64) < 32)
    assert torch.allclose(out[keys.OBSERVATION], env.observe(out[keys.STATE_FACTORS], action))


def _revealing_rollout(env, name, steps, generator):
    """The scaffold's revealing action sequence, read off the true model: hold the action that raises the
    gate factor (lift / switch); probe_mass then walks the agent to a random side, probe_switch presses."""
    spec = env.spec_
    n, a_dim = env.batch_size[0], spec.action_dim
    gate = env.factor_names.index("lift" if name == "probe_mass" else "switch")
    td = env.reset()
    probe = torch.zeros(1, spec.num_factors)
    up = torch.zeros(1, a_dim)
    up[0, 1] = 1.0
    sign = torch.sign(env.transition_mean(probe, up)[0, gate] - env.transition_mean(probe, -up)[0, gate])
    side = torch.where(torch.rand(n, generator=generator) < 0.5, -1.0, 1.0)
    right = torch.zeros(1, a_dim)
    right[0, 0] = 1.0
    walk = torch.sign(env.transition_mean(probe, right)[0, 0] - env.transition_mean(probe, -right)[0, 0])
    frames = []
    for t in range(steps):
        action = torch.rand(n, a_dim, generator=generator) * 2 - 1
        action[:, 1] = sign
        if name == "probe_mass":
            action[:, 0] = side * walk
        else:
            action[:, 2] = 1.0
        td = env.step(td.set(keys.ACTION, action))
        frames.append(td["next"].select(keys.OBSERVATION, keys.STATE_FACTORS).clone())
        td = td["next"].clone()
    return torch.stack(frames, 1)  # [N, T]


@pytest.mark.parametrize("name", ["probe_mass", "probe_switch"])
def test_hidden_factor_needs_the_revealing_action(name):
    """Raw-observation probes on the last 20 steps of 200-step episodes: under uniform random actions no
    hidden factor is recoverable (R^2 < 0.1); under the revealing sequence the revealed one is (> 0.8)."""
    n, steps, last = 96, 200, 20
    g = torch.Generator().manual_seed(0)
    env = FactoredPOMDPEnv(name, num_envs=n, seed=0)
    hidden = list(env.spec_.hidden_factors)
    index = [env.factor_names.index(h) for h in hidden]
    groups = torch.arange(n).unsqueeze(-1).expand(n, last).reshape(-1)

    def r2(frames):
        obs = frames[keys.OBSERVATION][:, -last:].reshape(n * last, -1)
        fac = frames[keys.STATE_FACTORS][:, -last:, index].reshape(n * last, -1)
        return probe_r2(obs, fac, names=hidden, groups=groups, steps=600)

    torch.manual_seed(0)
    rand = env.rollout(steps, break_when_any_done=False)["next"]
    random_r2 = r2(rand)
    assert max(random_r2.values()) < 0.1, random_r2
    env = FactoredPOMDPEnv(name, num_envs=n, seed=0)
    roll = _revealing_rollout(env, name, steps, g)
    if name == "probe_mass":  # the cube on the agent's side shows: probe each mass where it is shown
        side = roll[keys.STATE_FACTORS][:, -1, 0] >= 0
        for h, rows in (("mass_a", side), ("mass_b", ~side)):
            k = env.factor_names.index(h)
            m = int(rows.sum())
            obs = roll[keys.OBSERVATION][rows, -last:].reshape(m * last, -1)
            fac = roll[keys.STATE_FACTORS][rows, -last:, k:k + 1].reshape(m * last, 1)
            got = probe_r2(obs, fac, names=[h], groups=torch.arange(m).unsqueeze(-1).expand(m, last).reshape(-1),
                           steps=600)
            assert got[h] > 0.8, (h, got)
    else:
        got = r2(roll)
        assert got["wiring"] > 0.8, got
