"""The expandable latent (``mist_torchrl.world_model.growth``): growth is function-preserving, the new coordinates
train, the optimizer's state is carried, and the grown agent is described by its spec."""

import contextlib
import itertools
from unittest import mock

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp
from torchrl.modules import RSSMRolloutV3
from torchrl.modules.models import model_based

from mist_torchrl.agent import agent_spec, load_agent, make_agent
from mist_torchrl.envs import EnvFactory
from mist_torchrl.training.checkpoint import save_checkpoint
from mist_torchrl.training.optim import make_dreamer_optimizer
from mist_torchrl.world_model import grow_latent, grown_spec

TINY = {"hidden_dim": 16, "rnn_hidden_dim": 16, "num_categoricals": 4, "num_classes": 4, "obs_embed_dim": 16,
        "mlp_layers": 1, "num_blocks": 4, "imagination_horizon": 4}
GROW = 8  # two new categoricals of 4 classes
B, T = 2, 8
_MAX_CATEGORICALS = 64


@contextlib.contextmanager
def shared_draws(seed: int):
    """Categorical draws that are the same for the old categoricals whatever their number: the ``k``-th draw of a
    run takes its uniforms from a table of ``_MAX_CATEGORICALS`` columns seeded by ``(seed, k)``, so an old and a
    grown model sample the same old categoricals from the same logits. TorchRL's rollout draws its own uniforms up
    front (``C`` per step, a count that growth changes); they are ignored here, and the rollout runs under a forked
    global RNG so that the draws after it (actions in imagination, MINE's shuffles) are the same in both runs."""
    calls = itertools.count()
    draw_categorical = model_based._straight_through_categorical
    rollout_forward = RSSMRolloutV3.forward

    def draw(logits, unimix=0.0, uniform=None):
        assert logits.shape[-2] <= _MAX_CATEGORICALS
        generator = torch.Generator().manual_seed(seed * 100_003 + next(calls))
        table = torch.rand(*logits.shape[:-2], _MAX_CATEGORICALS, generator=generator)
        return draw_categorical(logits, unimix, table[..., :logits.shape[-2]])

    def forward(self, tensordict):
        with torch.random.fork_rng(devices=[]):
            return rollout_forward(self, tensordict)

    with mock.patch.object(model_based, "_straight_through_categorical", draw), \
            mock.patch.object(RSSMRolloutV3, "forward", forward):
        torch.manual_seed(seed)
        yield


def _env():
    return EnvFactory(suite="factored", task="default")(num_envs=B, seed=0)


def _trained_agent(mist: bool, horizon: int = 1):
    """A tiny agent on the factored env after two updates (weights, optimizer state and return statistics away from
    their initial values), its optimizer, and a rollout batch ``[B, T]`` of the env. ``horizon > 1``: MIST-WM with
    multi-step sufficiency (the structure's masked dynamics reads and writes the latent)."""
    env = _env()
    structure = {"masked_dynamics": horizon > 1} if mist else None
    spec = agent_spec(env, dreamer=TINY, structure=structure,
                      structure_loss={"sufficiency_horizon": horizon} if mist else None)
    parts = make_agent(spec)
    with torch.no_grad():  # weights that differ from a fresh build
        for p in parts.loss.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    optimizer = make_dreamer_optimizer(parts.loss, model_lr=1e-3, lr=1e-3, agc=0.3, warmup_steps=0,
                                       structure=parts.structure, structure_lr=1e-3)
    data = env.rollout(T)
    if mist:
        parts.loss.structure_loss.set_progress(0.5)  # MI and sparsity weights away from 0
    for _ in range(2):
        _loss_total(parts.loss(_batch(data, parts))).backward()
        optimizer.step()
        optimizer.zero_grad()
        parts.target_updater.step()  # the slow critic moves off its initial copy
    return parts, optimizer, data


def _batch(data, parts):
    batch = data.clone()
    batch.update(parts.sample_template(B, T))
    return batch


def _loss_total(out):
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def _outputs(parts, data, seed=3):
    """What the agent predicts on ``data`` under :func:`shared_draws`: the world model's slice (posterior, beliefs,
    reconstruction, reward, continuation), the whole loss (imagination, actor, value, structure), the actor's action
    distribution and the value (and its slow target) on the posterior latents."""
    with shared_draws(seed):
        world = parts.world_model(_batch(data, parts))
    with shared_draws(seed):
        loss = parts.loss(_batch(data, parts))
    latent = TensorDict({"state": world["next", "state"], "belief": world["next", "belief"]}, world.batch_size)
    with shared_draws(seed):
        actor = parts.actor(latent.clone())
        value = parts.value(latent.clone())
        target = parts.loss.value_loss.target_value_model_params.to_module(parts.value)
        with target:
            slow = parts.value(latent.clone())
    return {"world": world, "loss": loss, "actor": actor, "value": value, "slow": slow}


# Entries that must be equal, with the latent ones compared on the old coordinates. Not compared: the KL terms of
# the world-model loss (they sum over the categoricals, new ones included) and the sparsity term (a fraction of all
# masked coordinates); these are losses, not predictions.
def _pairs(old, new, state_dim, num_categoricals):
    S, C = state_dim, num_categoricals
    world_o, world_n = old["world"], new["world"]
    yield "posterior state", world_o["next", "state"], world_n["next", "state"][..., :S]
    yield "posterior logits", world_o["next", "posterior_logits"], world_n["next", "posterior_logits"][..., :C, :]
    yield "prior logits", world_o["next", "prior_logits"], world_n["next", "prior_logits"][..., :C, :]
    for key in ("belief", "reco_observation", "reward", "continue_pred"):
        yield key, world_o["next", key], world_n["next", key]
    for key in ("loss_model_reco", "loss_model_reward", "loss_model_continue", "loss_actor", "actor_entropy",
                "loss_value", "value_slow_loss", "loss_replay_value", "replay_value", "loss_mist_sufficiency",
                "loss_mist_mi", "mist_mi_estimate"):
        if old["loss"].get(key, None) is not None:
            yield key, old["loss"][key], new["loss"][key]
    for key in ("loc", "scale", "action", "action_log_prob"):
        yield f"actor {key}", old["actor"][key], new["actor"][key]
    yield "value", old["value"]["state_value"], new["value"]["state_value"]
    yield "slow value", old["slow"]["state_value"], new["slow"]["state_value"]


def _max_differences(old_parts, new_parts, data):
    old, new = _outputs(old_parts, data), _outputs(new_parts, data)
    C = old_parts.spec["dreamer"]["num_categoricals"]
    return {name: (a.float() - b.float()).abs().max().item()
            for name, a, b in _pairs(old, new, old_parts.state_dim, C)}


@pytest.mark.parametrize("mist,horizon", [(True, 1), (False, 1), (True, 3)], ids=["mist", "dreamer", "mist-dynamics"])
def test_growth_preserves_what_the_agent_predicts_on_the_old_task(mist, horizon):
    parts, optimizer, data = _trained_agent(mist, horizon)
    grown = grow_latent(parts, grow=GROW, optimizer=optimizer, seed=1)
    assert grown.parts.state_dim == parts.state_dim + GROW
    assert (grown.parts.structure is not None) == mist
    diff = _max_differences(parts, grown.parts, data)
    assert len(diff) >= (25 if mist else 22)
    bad = {k: v for k, v in diff.items() if v > 1e-5}
    assert not bad, bad

    # The check has teeth: a grown agent whose old weights were not copied predicts something else ...
    fresh = make_agent(grown.spec)
    if mist:
        fresh.loss.structure_loss.set_progress(0.5)
    uncopied = _max_differences(parts, fresh, data)
    assert uncopied["reco_observation"] > 1e-2 and uncopied["prior logits"] > 1e-2 and uncopied["value"] > 1e-3
    # ... and so does one whose decoder reads the new coordinates with nonzero columns.
    decoder = grown.parts.world_model[3].module.mlp.model[0]
    with torch.no_grad():
        decoder.weight[:, parts.state_dim:parts.state_dim + GROW] = 1.0
    assert _max_differences(parts, grown.parts, data)["reco_observation"] > 1e-2


@pytest.mark.parametrize("mist", [True, False], ids=["mist", "dreamer"])
def test_the_new_coordinates_get_gradients_from_one_loss_backward(mist):
    parts, optimizer, data = _trained_agent(mist)
    grown = grow_latent(parts, grow=GROW, optimizer=optimizer, seed=1).parts
    if mist:
        grown.loss.structure_loss.set_progress(0.5)
    _loss_total(grown.loss(_batch(data, grown))).backward()
    S, new = parts.state_dim, slice(parts.state_dim, parts.state_dim + GROW)
    wm = grown.world_model
    columns = {  # consumers: the new input columns
        "prior state_projection": wm[2].rssm_prior.module.rnn.state_projection[0].weight,
        "decoder": wm[3].module.mlp.model[0].weight,
        "reward head": wm[4].module.model[0].weight,
        "continuation head": wm[6].module.model[0].weight,
        "actor": grown.actor.module[1 if mist else 0].module.backbone.model[0].weight,
        "value": grown.value[1 if mist else 0].module.model[0].weight,
    }
    if mist:
        columns["masked reward head"] = grown.structure.reward_head.model[0].weight
        columns["MINE statistics"] = grown.structure.mine.statistics.net[0].weight
    rows = {  # producers: the new output rows (the KL terms train them from the first update)
        "posterior logits": grown.posterior_net.obs_rnn_to_post_projector[-1].weight,
        "prior logits": grown.prior_net.rnn_to_prior_projector[-1].weight,
    }
    if mist:
        rows["mask b_gate"] = grown.structure.mask.b_gate  # the sparsity term
    for name, weight in columns.items():
        assert weight.shape[1] > S and weight.grad is not None, name
        assert weight.grad[:, new].abs().sum() > 0, name
    for name, weight in rows.items():
        assert weight.grad is not None and weight.grad[new].abs().sum() > 0, name
    assert all(p.requires_grad for p in grown.loss.parameters())


@pytest.mark.parametrize("kind", ["dreamer", "adam"])
def test_the_optimizer_state_of_the_old_parameters_is_carried(kind):
    parts, optimizer, data = _trained_agent(mist=True)
    if kind == "adam":  # torch's Adam over the same groups, two steps
        optimizer = torch.optim.Adam([{"params": g["params"], "lr": g["lr"]} for g in optimizer.param_groups])
        for _ in range(2):
            _loss_total(parts.loss(_batch(data, parts))).backward()
            optimizer.step()
            optimizer.zero_grad()
    moments = ("rms", "momentum") if kind == "dreamer" else ("exp_avg", "exp_avg_sq")
    grown = grow_latent(parts, grow=GROW, optimizer=optimizer, seed=1)
    new_opt = grown.optimizer
    assert type(new_opt) is type(optimizer)
    assert [len(g["params"]) for g in new_opt.param_groups] == [len(g["params"]) for g in optimizer.param_groups]
    for g_old, g_new in zip(optimizer.param_groups, new_opt.param_groups):
        assert {k: v for k, v in g_old.items() if k != "params"} == {k: v for k, v in g_new.items() if k != "params"}
    new_params = {id(p) for p in grown.parts.loss.parameters()}
    assert all(id(p) in new_params for g in new_opt.param_groups for p in g["params"])

    S, new = parts.state_dim, slice(parts.state_dim, parts.state_dim + GROW)
    old_named, new_named = dict(parts.loss.named_parameters()), dict(grown.parts.loss.named_parameters())
    widened = 0
    for name, p_old in old_named.items():
        p_new = new_named[name]
        if p_old not in optimizer.state:
            continue
        for m in moments:
            before, after = optimizer.state[p_old][m], new_opt.state[p_new][m]
            assert before.abs().sum() > 0, (name, m)
            if p_old.shape == p_new.shape:
                assert torch.equal(before, after), (name, m)
                continue
            widened += 1
            if p_old.dim() == 2 and p_old.shape[1] != p_new.shape[1]:  # new input columns
                assert torch.equal(after[:, :S], before[:, :S]) and torch.equal(after[:, S + GROW:], before[:, S:])
                assert torch.equal(after[:, new], torch.zeros_like(after[:, new]))
            else:  # new output rows, mask entries
                assert torch.equal(after[:S], before[:S]) and torch.equal(after[S + GROW:], before[S:])
                assert torch.equal(after[new], torch.zeros_like(after[new])), (name, m)
    assert widened >= 2 * 12  # the producers, the consumers and the mask, two moments each

    # The grown optimizer steps the grown agent, old parameters' state continuing from where it was.
    _loss_total(grown.parts.loss(_batch(data, grown.parts))).backward()
    new_opt.step()
    if kind == "dreamer":
        assert new_opt.param_groups[0]["step"] == optimizer.param_groups[0]["step"] + 1


@pytest.mark.parametrize("grow", [0, -8, 6, 5, 2.0, True])
def test_a_bad_grow_is_refused_naming_it(grow):
    parts, optimizer, _ = _trained_agent(mist=False)
    with pytest.raises(ValueError, match=f"grow={grow!r}"):
        grow_latent(parts, grow=grow, optimizer=optimizer)
    if isinstance(grow, int) and not isinstance(grow, bool) and grow > 0:
        with pytest.raises(ValueError, match="not a multiple of num_classes=4"):
            grown_spec(parts.spec, grow=grow)


def test_latents_growth_cannot_preserve_are_refused_by_name():
    env = _env()
    spec = agent_spec(env, dreamer=TINY)
    for change, match in (({"independent_blocks": True}, "independent_blocks"),
                          ({"obs_shape": [3, 16, 16], "obs_key": "pixels"}, "pixels")):
        bad = {**spec, "dreamer": {**spec["dreamer"], **change}}
        with pytest.raises(ValueError, match=match):
            grown_spec(bad, grow=GROW)
    parts = make_agent(spec)
    parts.spec = None
    with pytest.raises(ValueError, match="make_agent"):
        grow_latent(parts, grow=GROW)


@pytest.mark.parametrize("mist", [True, False], ids=["mist", "dreamer"])
def test_the_grown_agent_is_described_by_its_spec(tmp_path, mist):
    parts, optimizer, data = _trained_agent(mist)
    grown = grow_latent(parts, grow=GROW, optimizer=optimizer, seed=1)
    spec = grown.spec
    assert spec is grown.parts.spec and spec == grown_spec(parts.spec, grow=GROW)
    assert spec["dreamer"]["num_categoricals"] == 4 + GROW // 4
    assert parts.spec["dreamer"]["num_categoricals"] == 4  # the old spec is untouched
    if mist:
        assert spec["structure"]["state_dim"] == parts.state_dim + GROW
        assert grown.parts.structure.mask.b_gate.shape == (parts.state_dim + GROW + parts.belief_dim,)
    rebuilt = make_agent(spec)
    rebuilt.loss.load_state_dict(grown.parts.loss.state_dict())
    save_checkpoint(tmp_path, state={"agent": spec, "loss": grown.parts.loss.state_dict(), "counters": {"frames": 1}})
    loaded, _ = load_agent(tmp_path)
    for again in (rebuilt, loaded):
        mine, theirs = grown.parts.loss.state_dict(), again.loss.state_dict()
        assert mine.keys() == theirs.keys()
        assert all(torch.equal(mine[k], theirs[k]) or (mine[k].isnan().all() and theirs[k].isnan().all())
                   for k in mine)
    # A second growth (the next task) from the grown agent keeps the function too.
    twice = grow_latent(grown.parts, grow=4, seed=2)
    assert twice.spec["dreamer"]["num_categoricals"] == 4 + GROW // 4 + 1 and twice.optimizer is None
    diff = _max_differences(grown.parts, twice.parts, data)
    assert max(diff.values()) <= 1e-5, diff


def test_the_collection_policy_acts_as_before_on_the_old_task():
    parts, optimizer, _ = _trained_agent(mist=True)
    grown = grow_latent(parts, grow=GROW, optimizer=optimizer, seed=1).parts
    factory = EnvFactory(suite="factored", task="default")
    out = []
    for agent in (parts, grown):
        env = factory(num_envs=B, seed=4, state_dim=agent.state_dim, belief_dim=agent.belief_dim)
        td = env.reset()
        steps = []
        with shared_draws(5), torch.no_grad():
            for _ in range(4):  # the policy's own recurrence: its next belief feeds the next step
                td = agent.policy(td)
                steps.append(td.select("action", ("next", "belief")).clone())
                td = step_mdp(env.step(td))
        out.append(steps)
    for a, b in zip(*out):
        assert torch.allclose(a["action"], b["action"], atol=1e-6)
        assert torch.allclose(a["next", "belief"], b["next", "belief"], atol=1e-6)


def test_an_earlier_mask_on_the_grown_latent_keeps_its_selection_and_closes_the_new_coordinates():
    """The earlier task's mask, placed on the latent grown twice since (:func:`earlier_mask_state`), gates the old
    coordinates as it gated them on the old latent and closes every added one; the grown mask itself would open
    them (a fresh mask's entries), so the closing is the function's, not growth's."""
    from mist_torchrl.world_model import earlier_mask_state

    parts, optimizer, _ = _trained_agent(mist=True)
    with torch.no_grad():  # a selection: some gates closed, some open
        parts.structure.mask.b_gate.copy_(torch.linspace(-2.0, 2.0, parts.structure.mask.b_gate.numel()))
    old_state = {k: v.clone() for k, v in parts.structure.mask.state_dict().items()}
    grown = grow_latent(grow_latent(parts, grow=GROW, optimizer=optimizer, seed=1).parts, grow=GROW, seed=2).parts
    S, H, new = parts.state_dim, parts.belief_dim, slice(parts.state_dim, parts.state_dim + 2 * GROW)
    state, belief = torch.rand(64, grown.state_dim), torch.randn(64, H)
    _, grown_gate = grown.structure.masked(state, belief)
    assert grown_gate[:, new].all()  # growth opens the new coordinates
    grown.structure.mask.load_state_dict(earlier_mask_state(old_state, state_dim=S, new_state_dim=grown.state_dim))
    _, gate = grown.structure.masked(state, belief)
    _, old_gate = parts.structure.masked(state[:, :S], belief)
    assert not gate[:, new].any()
    torch.testing.assert_close(torch.cat([gate[:, :S], gate[:, S + 2 * GROW:]], -1), old_gate)
    with pytest.raises(ValueError, match="smaller than the mask's state_dim"):
        earlier_mask_state(old_state, state_dim=S, new_state_dim=S - 4)
