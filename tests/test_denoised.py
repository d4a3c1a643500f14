"""latent="denoised" (src/mist_torchrl/world_model/denoised.py): the parts' gradient flow, the additive reward and
imagination's r_x, the actor's input, the per-part KL pricing, the refusals, and the stock path left as it was."""

from __future__ import annotations

import pytest
import torch
from agents import DEBUG_DREAMER, MIST_LOSS, MIST_STRUCTURE
from tensordict import TensorDict

from mist_torchrl import keys
from mist_torchrl.agent import agent_spec, make_agent
from mist_torchrl.envs import EnvFactory
from mist_torchrl.world_model.denoised import PARTS, PartedDreamerV3ModelLoss, denoised_options


@pytest.fixture(scope="module")
def env():
    env = EnvFactory(suite="factored", task="default")(num_envs=2, seed=0)
    yield env
    env.close()


def _agent(env, *, mist: bool = True, latent: str = "denoised", **options):
    """A debug agent on ``latent`` (its options ``options``), with the MIST structure or (``mist=False``) without."""
    dreamer = {**DEBUG_DREAMER, "latent": latent, latent: options}
    if not mist:
        return make_agent(agent_spec(env, dreamer=dreamer))
    return make_agent(agent_spec(env, dreamer=dreamer, structure=dict(MIST_STRUCTURE),
                                 structure_loss={**MIST_LOSS, "total_steps": 100}))


def _latent(parts, batch: int = 3, *, grad: bool = False):
    state = torch.rand(batch, parts.state_dim, requires_grad=grad)
    belief = torch.randn(batch, parts.belief_dim, requires_grad=grad)
    return state, belief


def _sample(parts, env, batch: int = 2, time: int = 6) -> TensorDict:
    obs_dim = env.observation_spec[keys.OBSERVATION].shape[-1]
    action_dim = env.action_spec.shape[-1]
    flags = torch.zeros(batch, time, 1, dtype=torch.bool)
    return TensorDict({
        keys.OBSERVATION: torch.randn(batch, time, obs_dim), keys.ACTION: torch.rand(batch, time, action_dim) * 2 - 1,
        keys.IS_INIT: flags.clone(), **parts.sample_template(batch, time),
        "next": {keys.OBSERVATION: torch.randn(batch, time, obs_dim), keys.REWARD: torch.randn(batch, time, 1),
                 "done": flags.clone(), "terminated": flags.clone()},
    }, [batch, time])


def _loc_scale(actor, state, belief) -> torch.Tensor:
    """The actor's ``[loc, scale]``: its modules up to the action distribution."""
    td = TensorDict({keys.STATE: state, keys.BELIEF: belief}, state.shape[:-1])
    for module in list(actor.module)[:-1]:
        td = module(td)
    return torch.cat([td.get("loc"), td.get("scale")], -1)


def test_prior_parts_read_only_their_inputs(env):
    """x's prior output gets no gradient from y / z (states or beliefs); y's none from the action; z's reads all."""
    parts = _agent(env)
    layout, prior = parts.latent_layout, parts.prior_net
    state, belief = _latent(parts, grad=True)
    action = torch.rand(3, env.action_spec.shape[-1], requires_grad=True)
    logits, _, next_belief = prior(state, belief, action)
    c, h = layout.num_categoricals, layout.rnn_hidden_dim
    s_dim = layout.part_state_dim
    for i, part in enumerate(PARTS):
        out = logits[:, i * c:(i + 1) * c].sum() + next_belief[:, i * h:(i + 1) * h].sum()
        g_state, g_belief, g_action = torch.autograd.grad(out, [state, belief, action], retain_graph=True,
                                                          allow_unused=True)
        g_state = g_state.abs().reshape(3, len(PARTS), s_dim).sum((0, 2))
        g_belief = g_belief.abs().reshape(3, len(PARTS), h).sum((0, 2))
        reads = {"x": ("x",), "y": ("y",), "z": ("x", "y", "z")}[part]
        for j, other in enumerate(PARTS):
            assert (g_state[j] > 0) == (other in reads), (part, other, "state")
            assert (g_belief[j] > 0) == (other in reads), (part, other, "belief")
        action_read = g_action is not None and bool(g_action.abs().sum() > 0)
        assert action_read == (part != "y"), part


def test_posterior_parts_read_their_own_belief(env):
    parts = _agent(env)
    _, belief = _latent(parts, grad=True)
    embedding = torch.randn(3, DEBUG_DREAMER["obs_embed_dim"])
    logits, _ = parts.posterior_net(belief, embedding)
    c, h = parts.latent_layout.num_categoricals, parts.latent_layout.rnn_hidden_dim
    for i, _part in enumerate(PARTS):
        (grad,) = torch.autograd.grad(logits[:, i * c:(i + 1) * c].sum(), belief, retain_graph=True)
        read = grad.abs().reshape(3, len(PARTS), h).sum((0, 2)) > 0
        assert read.tolist() == [j == i for j in range(len(PARTS))]


def test_reward_is_additive_and_imagination_reads_x_alone(env):
    parts = _agent(env)
    layout = parts.latent_layout
    with torch.no_grad():  # give the zero-initialised heads' output layers weights, so that they can differ
        for head in parts.loss.model_loss.world_model.module[4].module.heads.values():
            for p in head.parameters():
                p.normal_()
    reward = parts.loss.model_loss.world_model.module[4].module
    state, belief = _latent(parts)
    total, r_x, r_y = reward(state, belief)
    torch.testing.assert_close(total, r_x + r_y)
    assert not torch.allclose(r_x, r_y)
    # Imagination's reward is r_x: changing y and z leaves it unchanged, changing x does not.
    imagined = parts.imagination_env.world_model.module[1]
    td = TensorDict({keys.STATE: state, keys.BELIEF: belief}, [3])
    before = imagined(td.clone()).get(keys.REWARD)
    torch.testing.assert_close(before, r_x)
    split = layout.split(state, belief)
    noisy = {p: (torch.rand_like(s), torch.randn_like(h)) if p != "x" else (s, h) for p, (s, h) in split.items()}
    state_yz = torch.cat([noisy[p][0] for p in PARTS], -1)
    belief_yz = torch.cat([noisy[p][1] for p in PARTS], -1)
    after = imagined(TensorDict({keys.STATE: state_yz, keys.BELIEF: belief_yz}, [3])).get(keys.REWARD)
    torch.testing.assert_close(after, before)
    assert not torch.allclose(reward(state_yz, belief_yz)[2], r_y)  # r_y did read y
    moved = imagined(TensorDict({keys.STATE: state, keys.BELIEF: belief + 1.0}, [3])).get(keys.REWARD)
    assert not torch.allclose(moved, before)


@pytest.mark.parametrize("mist", [True, False])
def test_actor_reads_x_alone(env, mist):
    """Perturbing y / z leaves the action distribution unchanged (with and without the MIST mask)."""
    parts = _agent(env, mist=mist)
    layout = parts.latent_layout
    state, belief = _latent(parts)
    actor = parts.actor

    def loc_scale(s, b):
        return _loc_scale(actor, s, b)

    with torch.no_grad():
        before = loc_scale(state, belief)
        s_x, h_x = layout.split(state, belief)["x"]
        x_state, x_belief = layout.part_state_dim, layout.rnn_hidden_dim
        other_state = torch.cat([s_x, torch.rand(3, parts.state_dim - x_state)], -1)
        other_belief = torch.cat([h_x, torch.randn(3, parts.belief_dim - x_belief)], -1)
        torch.testing.assert_close(loc_scale(other_state, other_belief), before)
        moved_belief = torch.cat([h_x + 1.0, belief[:, x_belief:]], -1)
        assert not torch.allclose(loc_scale(state, moved_belief), before)
    assert parts.value.in_keys == [keys.STATE, keys.BELIEF]


def test_xy_actor_input_reads_y_too(env):
    parts = _agent(env, actor_input="xy")
    layout = parts.latent_layout
    assert parts.structure.state_dim == 2 * layout.part_state_dim
    state, belief = _latent(parts)
    with torch.no_grad():
        before = _loc_scale(parts.actor, state, belief)
        moved = belief.clone()
        moved[:, layout.rnn_hidden_dim:2 * layout.rnn_hidden_dim] += 1.0
        assert not torch.allclose(_loc_scale(parts.actor, state, moved), before)
        moved = belief.clone()
        moved[:, 2 * layout.rnn_hidden_dim:] += 1.0  # z: still not read
        torch.testing.assert_close(_loc_scale(parts.actor, state, moved), before)


def test_kl_is_priced_by_part(env):
    """loss_model_dynamic / representation are the weighted per-part terms: x at 1, y and z at beta."""
    torch.manual_seed(0)
    parts = _agent(env, beta=0.5, free_nats=0.0)
    model_loss = parts.loss.model_loss
    assert isinstance(model_loss, PartedDreamerV3ModelLoss)
    losses, _ = model_loss(_sample(parts, env))
    kl = {p: float(losses.get(f"kl_{p}")) for p in PARTS}
    expected = kl["x"] + 0.5 * (kl["y"] + kl["z"])
    assert float(losses.get("loss_model_representation")) == pytest.approx(
        model_loss.lambda_representation * expected, rel=1e-5)
    assert float(losses.get("loss_model_dynamic")) == pytest.approx(model_loss.lambda_dynamic * expected, rel=1e-5)


def test_whole_loss_backpropagates(env):
    parts = _agent(env)
    out = parts.loss(_sample(parts, env))
    total = sum(v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_"))
    total.backward()
    grads = [p.grad for p in parts.prior_net.priors["z"].parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)
    assert parts.structure.state_dim == parts.latent_layout.part_state_dim


def test_free_nats_options():
    assert denoised_options(None, free_bits=1.0)["free_nats"] == {"x": 1.0, "y": 1.0, "z": 1.0}
    assert denoised_options({"free_nats": 3}, free_bits=1.0)["free_nats"] == {"x": 3.0, "y": 3.0, "z": 3.0}
    parts = denoised_options({"free_nats": {"x": 3, "y": 1, "z": 0.5}}, free_bits=1.0)["free_nats"]
    assert parts == {"x": 3.0, "y": 1.0, "z": 0.5}


@pytest.mark.parametrize(("dreamer", "match"), [
    ({"latent": "denoisd"}, "latent='denoisd' is not a latent; valid values: stock, denoised, repo"),
    ({"latent": "stock", "denoised": {"beta": 0.5}}, "latent='denoised' only"),
    ({"latent": "denoised", "denoised": {"betta": 0.5}}, r"unknown denoised latent options \['betta'\]"),
    ({"latent": "denoised", "denoised": {"actor_input": "z"}}, "actor_input='z'; valid values: x, xy"),
    ({"latent": "denoised", "denoised": {"beta": -1}}, "beta must be >= 0"),
    ({"latent": "denoised", "denoised": {"free_nats": {"x": 1}}}, "one value per part"),
    ({"latent": "denoised", "independent_blocks": True}, "does not support independent_blocks"),
    ({"latent": "denoised", "obs_shape": [3, 64, 64], "obs_key": "pixels"}, "vector observations only"),
])
def test_refusals_name_the_bad_value(env, dreamer, match):
    spec = agent_spec(env, dreamer={**DEBUG_DREAMER, **dreamer})
    with pytest.raises(ValueError, match=match):
        make_agent(spec)


def test_stock_spec_and_agent_unchanged(env):
    """The stock spec has no latent keys, and latent="stock" builds the very same weights as leaving it out."""
    spec = agent_spec(env, dreamer=dict(DEBUG_DREAMER), structure=dict(MIST_STRUCTURE), structure_loss=dict(MIST_LOSS))
    assert "latent" not in spec["dreamer"] and "denoised" not in spec["dreamer"]
    torch.manual_seed(0)
    plain = make_agent(spec)
    torch.manual_seed(0)
    named = make_agent({**spec, "dreamer": {**spec["dreamer"], "latent": "stock"}})
    assert plain.latent_layout is None and plain.actor_view is not None
    a, b = plain.loss.state_dict(), named.loss.state_dict()
    assert list(a) == list(b)
    for k in a:  # MINE's log_ema starts as nan
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, equal_nan=True)


def test_report_probes_each_part(env, monkeypatch):
    """``factor_r2_parts``: each part probed from its own ``[z probabilities, h]``; the mask rows over x."""
    from mist_torchrl.envs import make_env
    from mist_torchrl.envs.make import add_recurrent_primer
    from mist_torchrl.evaluation import report as report_module

    parts = _agent(env)
    layout = parts.latent_layout
    calls = []

    def fake_probe(features, targets, *, names, seed, groups, steps):  # the call's index stands in for every R^2
        calls.append(features.clone())
        return {n: float(len(calls) - 1) for n in names}

    monkeypatch.setattr(report_module, "probe_r2", fake_probe)

    def make_probe_env(n):
        return add_recurrent_primer(make_env("factored", spec="default", num_envs=n, seed=3),
                                    state_dim=parts.state_dim, belief_dim=parts.belief_dim)

    out = report_module.structure_report(parts, make_probe_env, episodes=2, per_round=2, steps=5)
    assert list(out["factor_r2_parts"]) == list(PARTS)
    full = calls[int(out["factor_r2_full"]["lamp"])]
    s, h = layout.part_state_dim, layout.rnn_hidden_dim
    for i, part in enumerate(PARTS):
        features = calls[int(out["factor_r2_parts"][part]["lamp"])]
        z_part, h_part = full[:, i * s:(i + 1) * s], full[:, layout.state_dim + i * h:layout.state_dim + (i + 1) * h]
        expected = torch.cat([z_part, h_part],
                             -1)
        assert torch.equal(features, expected), part
    assert out["mask_active_dims"] <= s + h


def test_survival_is_the_slope_of_the_held_change_on_the_full_change():
    from mist_torchrl.evaluation.counterfactual import episode_starts, survival_slopes

    episode = torch.tensor([0, 0, 0, 1, 1, 1])
    starts = episode_starts(episode)
    assert starts.tolist() == [0, 0, 0, 3, 3, 3]
    full = torch.tensor([[0.0, 1.0, 5.0], [1.0, 2.0, 5.001], [2.0, 0.0, 4.999], [1.0, 1.0, 2.0], [3.0, 2.0, 2.001],
                         [0.0, 4.0, 2.0]])  # column 2: fixed per episode up to a reading's jitter
    held = torch.stack([full[:, 0], full[starts, 1], full[:, 2]], -1)  # column 1 frozen at the episode start
    held[:, 0] = full[starts, 0] + 0.5 * (full[:, 0] - full[starts, 0])  # column 0 moves half as far
    assert survival_slopes(full, held, starts, ["half", "frozen", "still"]) == {
        "half": pytest.approx(0.5), "frozen": 0.0, "still": None}  # "still" barely changes within an episode


def test_the_counterfactual_decode_holds_the_named_parts_at_their_first_step(env):
    """On probe rollouts of an untrained denoised agent: the held parts equal their episode-start values and x is
    untouched; holding nothing reads every moving factor at survival 1, holding every part at 0 (whatever the
    observation probe learned, the readings of a decode that does not move within an episode do not move)."""
    from mist_torchrl.envs import make_env
    from mist_torchrl.envs.make import add_recurrent_primer
    from mist_torchrl.evaluation.counterfactual import counterfactual_survival, episode_starts, held_latent
    from mist_torchrl.evaluation.probes import collect_latents

    parts = _agent(env, mist=False)
    layout = parts.latent_layout
    probe_env = add_recurrent_primer(make_env("factored", spec="default", num_envs=4, seed=3),
                                     state_dim=parts.state_dim, belief_dim=parts.belief_dim)
    latents, factors = collect_latents(probe_env, parts.policy, steps=12,
                                       latent_keys=(keys.STATE, keys.BELIEF, parts.obs_key))
    probe_env.close()
    state, belief = latents.get(keys.STATE), latents.get(keys.BELIEF)
    starts = episode_starts(latents.get("episode"))
    held_state, held_belief = held_latent(layout, state, belief, starts, ("y", "z"))
    split, held = layout.split(state, belief), layout.split(held_state, held_belief)
    assert torch.equal(held["x"][0], split["x"][0]) and torch.equal(held["x"][1], split["x"][1])
    for part in ("y", "z"):
        assert torch.equal(held[part][0], split[part][0][starts]) and torch.equal(held[part][1], split[part][1][starts])
    assert not torch.equal(held["y"][1], split["y"][1])  # the beliefs do move, so holding them is a change
    names = ["agent_x", "agent_y", "goal_x", "goal_y", "lamp", "noise"]
    kwargs = {"names": names, "steps": 50}
    nothing = counterfactual_survival(parts, latents, factors, hold=(), **kwargs)
    everything = counterfactual_survival(parts, latents, factors, hold=PARTS, **kwargs)
    default = counterfactual_survival(parts, latents, factors, **kwargs)
    moving = [n for n, v in nothing["survival"].items() if v is not None]
    assert moving and all(nothing["survival"][n] == pytest.approx(1.0) for n in moving)
    assert all(everything["survival"][n] == pytest.approx(0.0, abs=1e-6) for n in moving)
    assert default["held"] == ["y", "z"] and set(default["observation_probe_r2"]) == set(names)
    with pytest.raises(ValueError, match=r"hold names \['w'\], not parts of the latent; its parts: x, y, z"):
        held_latent(layout, state, belief, starts, ("w",))


@pytest.mark.parametrize(("override", "expected"), [
    ("mist.latent=foo", "mist.latent='foo' is not a latent; valid values: stock, denoised, repo"),
    ("mist.latent=denoised env.task=pixels", "mist.latent=denoised supports vector observations only"),
    ("mist.latent=denoised networks.independent_blocks=true", "does not support networks.independent_blocks=true"),
])
def test_recipe_refuses_before_compute(tmp_path, override, expected):
    from test_recipe import run_recipe

    proc = run_recipe(tmp_path, *override.split(), timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], proc.stderr
    assert not (tmp_path / "run").exists()  # nothing ran


def test_grow_latent_refuses_a_denoised_latent(env):
    from mist_torchrl.world_model import grow_latent

    with pytest.raises(ValueError, match="grows the stock latent only, not latent='denoised'"):
        grow_latent(_agent(env), grow=4)


@pytest.mark.slow
def test_recipe_debug_run_writes_the_parts(tmp_path):
    """``mist.latent=denoised`` end to end at debug sizes (1.5-4 min on 2 shared cores): the result JSON carries
    ``factor_r2_parts`` (one entry per part, every factor) and the masked probe."""
    import json

    from test_recipe import run_recipe

    out = tmp_path / "result.json"
    proc = run_recipe(tmp_path, "preset=debug", "mist.latent=denoised", f"eval.out={out}", "logger.backend=none",
                      "logger.progress=false", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    names = {"agent_x", "agent_y", "goal_x", "goal_y", "lamp", "noise"}
    assert list(result["factor_r2_parts"]) == list(PARTS)
    assert all(set(r2) == names for r2 in result["factor_r2_parts"].values())
    assert result["counterfactual"]["held"] == ["y", "z"] and set(result["counterfactual"]["survival"]) == names
    assert set(result["factor_r2_masked"]) == names and result["mist"]["latent"] == "denoised"
    assert result["latent_dims"] == 3 * (4 * 4 + 16)  # debug sizes, three parts
