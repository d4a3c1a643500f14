"""latent="repo" (src/mist_torchrl/world_model/repo.py): the gradient flow of the task part x (the decoder gives it
nothing, the reward reaches it, z's losses do not), x-only heads, imagination and actor, the dual variable holding
x's KL under its budget, checkpointing it, the refusals, and the recipe's run."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from agents import DEBUG_DREAMER
from tensordict import TensorDict
from test_denoised import _agent as _parted_agent
from test_denoised import _latent, _loc_scale, _sample
from torchrl.objectives import categorical_kl_terms

from mist_torchrl import keys
from mist_torchrl.agent import agent_spec, make_agent
from mist_torchrl.envs import EnvFactory
from mist_torchrl.world_model.repo import REPO_PARTS, RePoModelLoss, repo_options


@pytest.fixture(scope="module")
def env():
    env = EnvFactory(suite="factored", task="default")(num_envs=2, seed=0)
    yield env
    env.close()


def _agent(env, *, mist: bool = True, **repo):
    return _parted_agent(env, mist=mist, latent="repo", **repo)


def _grads(module: torch.nn.Module, loss: torch.Tensor) -> list[torch.Tensor]:
    """The gradient of ``loss`` on every parameter of ``module`` (zeros where it does not reach)."""
    params = list(module.parameters())
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]


def _reaches(module: torch.nn.Module, loss: torch.Tensor) -> bool:
    return any(bool(g.abs().sum() > 0) for g in _grads(module, loss))


def _model_terms(parts, env):
    torch.manual_seed(0)
    model_loss = parts.loss.model_loss
    with torch.no_grad():  # the reward head starts at zero output weights: give it some, so that it sends gradients
        for p in model_loss.world_model.module[4].module.net.parameters():
            p.normal_()
    return model_loss(_sample(parts, env))


def test_the_model_loss_is_repos(env):
    parts = _agent(env)
    assert isinstance(parts.loss.model_loss, RePoModelLoss)
    assert parts.latent_layout.parts == REPO_PARTS and parts.actor_parts == "x"
    assert parts.structure.state_dim == parts.latent_layout.part_state_dim  # the mask covers x
    assert parts.state_dim == 2 * parts.latent_layout.part_state_dim


def test_decoder_gives_x_nothing_and_z_something(env):
    """The reconstruction loss sends no gradient to x's prior or posterior networks; it trains z's (and the shared
    encoder)."""
    parts = _agent(env)
    losses, _ = _model_terms(parts, env)
    reco = losses.get("loss_model_reco").sum()
    prior, posterior = parts.prior_net.priors, parts.posterior_net.posteriors
    assert not _reaches(prior["x"], reco) and not _reaches(posterior["x"], reco)
    assert _reaches(prior["z"], reco) and _reaches(posterior["z"], reco)
    assert _reaches(parts.encoder, reco)


def test_reward_and_continuation_reach_x_not_z(env):
    parts = _agent(env)
    losses, _ = _model_terms(parts, env)
    prior, posterior = parts.prior_net.priors, parts.posterior_net.posteriors
    for key in ("loss_model_reward", "loss_model_continue"):
        loss = losses.get(key).sum()
        assert _reaches(posterior["x"], loss) and _reaches(prior["x"], loss), key
        assert not _reaches(posterior["z"], loss) and not _reaches(prior["z"], loss), key


def test_x_prior_gets_nothing_from_z(env):
    """x's prior reads neither z's state nor belief; z's prior reads x, but detached: no gradient of z's outputs
    (and so of z's KL) reaches x's inputs or x's networks."""
    parts = _agent(env)
    layout, prior = parts.latent_layout, parts.prior_net
    state, belief = _latent(parts, grad=True)
    action = torch.rand(3, env.action_spec.shape[-1], requires_grad=True)
    logits, _, next_belief = prior(state, belief, action)
    c, h, s = layout.num_categoricals, layout.rnn_hidden_dim, layout.part_state_dim
    for i, part in enumerate(REPO_PARTS):
        out = logits[:, i * c:(i + 1) * c].sum() + next_belief[:, i * h:(i + 1) * h].sum()
        g_state, g_belief = torch.autograd.grad(out, [state, belief], retain_graph=True)
        g_state = g_state.abs().reshape(3, 2, s).sum((0, 2))
        g_belief = g_belief.abs().reshape(3, 2, h).sum((0, 2))
        assert bool(g_state[1 - i] == 0) and bool(g_belief[1 - i] == 0), part  # nothing from the other part
        assert bool(g_belief[i] > 0), part
    # ... though z's prior does read x's values: moving x moves z's prior.
    with torch.no_grad():
        moved = belief.clone()
        moved[:, :h] += 1.0
        assert not torch.allclose(prior(state, moved, action)[0][:, c:], logits[:, c:])
    # At the loss level: z's KL terms reach z's networks and none of x's.
    _, out = parts.loss.model_loss(_sample(parts, env))  # the world model's output, live
    post, pri = out.get(("next", "posterior_logits")), out.get(("next", "prior_logits"))
    dyn, rep = categorical_kl_terms(post[..., c:, :], pri[..., c:, :], free_nats=0.0, unimix=0.01)
    kl_z = dyn + rep
    assert not _reaches(prior.priors["x"], kl_z) and not _reaches(parts.posterior_net.posteriors["x"], kl_z)
    assert _reaches(prior.priors["z"], kl_z)


@pytest.mark.parametrize("mist", [True, False])
def test_actor_and_value_read_x_alone(env, mist):
    parts = _agent(env, mist=mist)
    layout = parts.latent_layout
    state, belief = _latent(parts)
    x_state, x_belief = layout.part_state_dim, layout.rnn_hidden_dim

    def value(s, b):
        return parts.value(TensorDict({keys.STATE: s, keys.BELIEF: b}, [3])).get("state_value_logits")

    with torch.no_grad():
        for p in parts.value.module[-2].parameters():  # the value head starts at zero output weights: give it some
            p.normal_()
        before, value_before = _loc_scale(parts.actor, state, belief), value(state, belief)
        other_state = torch.cat([state[:, :x_state], torch.rand(3, parts.state_dim - x_state)], -1)
        other_belief = torch.cat([belief[:, :x_belief], torch.randn(3, parts.belief_dim - x_belief)], -1)
        torch.testing.assert_close(_loc_scale(parts.actor, other_state, other_belief), before)
        torch.testing.assert_close(value(other_state, other_belief), value_before)
        moved = torch.cat([belief[:, :x_belief] + 1.0, belief[:, x_belief:]], -1)
        assert not torch.allclose(_loc_scale(parts.actor, state, moved), before)
        assert not torch.allclose(value(state, moved), value_before)


def test_imagination_rolls_x_alone(env):
    """Imagination's transition steps x with x's own prior (the same step as the whole prior's x part) and holds z;
    its reward and the continuation read x alone."""
    parts = _agent(env)
    layout = parts.latent_layout
    state, belief = _latent(parts)
    action = torch.rand(3, env.action_spec.shape[-1]) * 2 - 1
    transition = parts.imagination_env.world_model.module[0].module
    with torch.no_grad():
        torch.manual_seed(5)
        _, s_next, h_next = transition(state, belief, action)
        torch.manual_seed(5)
        _, s_full, h_full = parts.prior_net(state, belief, action)
    split, full, start = (layout.split(s_next, h_next), layout.split(s_full, h_full), layout.split(state, belief))
    torch.testing.assert_close(split["x"][0], full["x"][0])
    torch.testing.assert_close(split["x"][1], full["x"][1])
    assert torch.equal(split["z"][0], start["z"][0]) and torch.equal(split["z"][1], start["z"][1])
    reward = parts.imagination_env.world_model.module[1]
    continuation = parts.loss.model_loss.world_model.module[-1].module
    with torch.no_grad():
        for head in (reward.module[0].module.net, continuation.net):
            for p in head.parameters():
                p.normal_()
        td = TensorDict({keys.STATE: state, keys.BELIEF: belief}, [3])
        r_before, c_before = reward(td.clone()).get(keys.REWARD), continuation(state, belief)
        x_s, x_h = layout.part_state_dim, layout.rnn_hidden_dim
        z_state = torch.cat([state[:, :x_s], torch.rand(3, x_s)], -1)
        z_belief = torch.cat([belief[:, :x_h], torch.randn(3, x_h)], -1)
        moved = TensorDict({keys.STATE: z_state, keys.BELIEF: z_belief}, [3])
        torch.testing.assert_close(reward(moved).get(keys.REWARD), r_before)
        torch.testing.assert_close(continuation(z_state, z_belief), c_before)
        x_moved = TensorDict({keys.STATE: state, keys.BELIEF: belief + 1.0}, [3])
        assert not torch.allclose(reward(x_moved).get(keys.REWARD), r_before)


def test_dual_variable_follows_the_budget(env):
    """``log_beta`` rises while KL_x is above epsilon and falls below it, by torch's Adam (lr beta_lr) on
    ``-log_beta * (KL_x - epsilon)``; it starts at log(beta_init)."""
    parts = _agent(env, epsilon=0.5, beta_init=1e-3, beta_lr=1e-2)
    loss = parts.loss.model_loss
    assert float(loss.log_beta) == pytest.approx(math.log(1e-3))
    reference = torch.nn.Parameter(torch.tensor(math.log(1e-3)))
    adam = torch.optim.Adam([reference], lr=1e-2)
    trace = [float(loss.log_beta)]
    for kl in (2.0, 1.5, 0.9) + (0.1, 0.0, 0.2) * 4:
        loss.dual_update(torch.tensor(kl))
        adam.zero_grad()
        (-reference * (kl - 0.5)).backward()
        adam.step()
        trace.append(float(loss.log_beta))
        assert float(loss.log_beta) == pytest.approx(float(reference), abs=1e-6)
    assert trace[1] > trace[0] and trace[2] > trace[1] and trace[3] > trace[2]  # KL above budget: beta grows
    steps = [b - a for a, b in itertools.pairwise(trace)]
    assert all(d < 0 for d in steps[-5:]) and trace[-1] < max(trace)  # below budget (momentum turned): it shrinks
    assert float(loss.beta) == pytest.approx(math.exp(trace[-1]))


def test_forward_weights_x_by_beta_and_steps_the_dual_once(env):
    """``loss_model_*`` KL terms are ``beta * KL_x`` (no free nats) plus z's with its free nats; a forward with
    gradients takes one dual step (in the direction of KL_x - epsilon), one without takes none."""
    parts = _agent(env, epsilon=1e-3, beta_init=0.5)
    loss = parts.loss.model_loss
    sample = _sample(parts, env)
    with torch.no_grad():
        losses, out = loss(sample)
    assert float(loss.dual_step) == 0 and float(loss.log_beta) == pytest.approx(math.log(0.5))
    c = parts.latent_layout.num_categoricals
    post, pri = out.get(("next", "posterior_logits")), out.get(("next", "prior_logits"))
    dyn_z, _ = categorical_kl_terms(post[..., c:, :], pri[..., c:, :], free_nats=1.0, unimix=loss.unimix)
    kl_x = float(losses.get("kl_x"))
    expected = loss.lambda_dynamic * (0.5 * kl_x + float(dyn_z))
    assert float(losses.get("loss_model_dynamic")) == pytest.approx(expected, rel=1e-5)
    assert float(losses.get("repo_beta")) == pytest.approx(0.5)
    losses, _ = loss(sample)
    assert float(loss.dual_step) == 1
    assert float(loss.log_beta) > math.log(0.5)  # KL_x > 1e-3 nats: beta grew
    assert float(losses.get("repo_beta")) == pytest.approx(0.5)  # the step's own weight is the one before


def test_dual_state_is_checkpointed(env):
    """``log_beta`` and its Adam moments are in the loss's state dict (what checkpoints save) and load back."""
    from mist_torchrl.training import DreamerLearner, make_dreamer_optimizer

    parts = _agent(env, beta_lr=1e-2)
    loss = parts.loss.model_loss
    for kl in (3.0, 2.0):
        loss.dual_update(torch.tensor(kl))
    state = parts.loss.state_dict()
    names = {"model_loss.log_beta", "model_loss.dual_exp_avg", "model_loss.dual_exp_avg_sq", "model_loss.dual_step"}
    assert names <= set(state)
    optimizer = make_dreamer_optimizer(parts.loss, model_lr=1e-3, lr=1e-3, agc=0.3, warmup_steps=1)
    assert not any(p is loss.log_beta for g in optimizer.param_groups for p in g["params"])  # its own optimiser

    def learner(agent):
        return DreamerLearner(parts=agent, optimizer=make_dreamer_optimizer(agent.loss, model_lr=1e-3, lr=1e-3, agc=0.3,
                                                                            warmup_steps=1),
                              replay_buffer=None, batch_size=2, seq_len=6, train_ratio=1, total_frames=10)

    fresh = _agent(env, beta_lr=1e-2)
    learner(fresh).load_state_dict(learner(parts).state_dict(), updates=0)
    for name in names:
        key = name.split(".", 1)[1]
        assert torch.equal(getattr(fresh.loss.model_loss, key), getattr(loss, key)), name
    assert float(fresh.loss.model_loss.dual_step) == 2


def test_options():
    assert repo_options(None) == {"epsilon": 0.5, "beta_init": 1e-5, "beta_lr": 1e-4}
    assert repo_options({"epsilon": 1}) == {"epsilon": 1.0, "beta_init": 1e-5, "beta_lr": 1e-4}


@pytest.mark.parametrize(("dreamer", "match"), [
    ({"latent": "repo", "repo": {"epsilon": 0}}, r"repo epsilon=0 is not valid; valid: a KL budget in nats > 0"),
    ({"latent": "repo", "repo": {"epsilon": -0.5}}, r"repo epsilon=-0.5 is not valid"),
    ({"latent": "repo", "repo": {"beta_init": 0.0}}, r"repo beta_init=0.0 is not valid; valid: the dual variable's"),
    ({"latent": "repo", "repo": {"beta_lr": "fast"}}, r"repo beta_lr='fast' is not valid; valid: the dual"),
    ({"latent": "repo", "repo": {"eps": 1}}, r"unknown repo latent options \['eps'\]; valid options: \['beta_init'"),
    ({"latent": "stock", "repo": {"epsilon": 1}}, "repo options \\['epsilon'\\] were given with latent='stock'"),
    ({"latent": "repo", "denoised": {"beta": 1}}, "denoised options \\['beta'\\] were given with latent='repo'"),
    ({"latent": "repo", "independent_blocks": True}, "latent='repo' does not support independent_blocks"),
    ({"latent": "repo", "obs_shape": [3, 64, 64], "obs_key": "pixels"}, "latent='repo' supports vector observations"),
])
def test_refusals_name_the_bad_value(env, dreamer, match):
    spec = agent_spec(env, dreamer={**DEBUG_DREAMER, **dreamer})
    with pytest.raises(ValueError, match=match):
        make_agent(spec)


def test_grow_latent_refuses_a_repo_latent(env):
    from mist_torchrl.world_model import grow_latent

    with pytest.raises(ValueError, match="grows the stock latent only, not latent='repo'"):
        grow_latent(_agent(env), grow=4)


@pytest.mark.parametrize(("override", "expected"), [
    ("mist.latent=repo mist.repo.epsilon=0", "mist.repo epsilon=0 is not valid; valid: a KL budget in nats > 0"),
    ("mist.latent=repo mist.repo.beta_lr=-1", "mist.repo beta_lr=-1 is not valid"),
    ("mist.latent=repo env.task=pixels", "mist.latent=repo supports vector observations only"),
    ("mist.latent=repo networks.independent_blocks=true", "mist.latent=repo does not support networks.independent"),
    ("mist.latent=repo sequence.tasks=[pair_reach,pair_lamp]", "sequence.grow > 0 with mist.latent=repo"),
])
def test_recipe_refuses_before_compute(tmp_path, override, expected):
    from test_recipe import run_recipe

    proc = run_recipe(tmp_path, *override.split(), timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], proc.stderr
    assert not (tmp_path / "run").exists()  # nothing ran


@pytest.mark.slow
def test_recipe_debug_run_writes_the_parts_and_resumes_the_dual(tmp_path):
    """``mist.latent=repo`` end to end at debug sizes (about 1 min a run on 2 shared cores): the result JSON carries
    ``factor_r2_parts`` for x and z and the traced ``kl_x`` / ``kl_z`` / ``repo_beta``; a run resumed from its
    800-frame checkpoint ends with the very dual variable (and weights) of the unbroken run."""
    import json

    from test_recipe import run_recipe

    common = ("preset=debug", "mist.latent=repo", "checkpoint.every=400", "logger.backend=none",
              "logger.progress=false", "eval.every=400")
    out, ckpt = tmp_path / "result.json", tmp_path / "ckpt"
    proc = run_recipe(tmp_path, *common, f"eval.out={out}", f"checkpoint.dir={ckpt}", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    names = {"agent_x", "agent_y", "goal_x", "goal_y", "lamp", "noise"}
    assert list(result["factor_r2_parts"]) == list(REPO_PARTS)
    assert all(set(r2) == names for r2 in result["factor_r2_parts"].values())
    assert set(result["factor_r2_masked"]) == names and result["mist"]["latent"] == "repo"
    assert result["counterfactual"]["held"] == ["z"] and set(result["counterfactual"]["survival"]) == names
    assert result["latent_dims"] == 2 * (4 * 4 + 16)  # debug sizes, two parts
    for key in ("kl_x", "kl_z", "repo_beta"):
        assert len(result["loss_curve"][key]) == len(result["loss_curve"]["frames"]) and key in result["final_losses"]

    half = torch.load(ckpt / "frames_000000800" / "state.pt", weights_only=True)["loss"]
    assert float(half["model_loss.dual_step"]) > 0
    resumed = tmp_path / "resumed"
    proc = run_recipe(tmp_path, *common, "eval.probe_episodes=0", f"resume={ckpt / 'frames_000000800'}",
                      f"checkpoint.dir={resumed}", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    want = torch.load(ckpt / "frames_000001200" / "state.pt", weights_only=True)["loss"]
    got = torch.load(resumed / "frames_000001200" / "state.pt", weights_only=True)["loss"]
    assert float(got["model_loss.dual_step"]) == float(want["model_loss.dual_step"]) > float(half["model_loss.dual_step"])
    for key, value in want.items():
        assert torch.equal(value, got[key]), key


def test_a_one_part_parted_latent_is_the_stock_model(env):
    """The parted machinery with one part holding the whole latent, on the stock agent's own weights, computes what
    the stock agent computes: the prior's steps (DenoisedPrior), imagination's transition (PartImaginationPrior),
    the heads on a part (PartHead), the per-part KL (PartedDreamerV3ModelLoss) and the part view. A wiring fault in
    any of them (a split, a concatenation, a weight, a free-nats rule) breaks the equality. (At the default spec and
    budget a one-part latent built this way trained like stock: RESULTS.md, issue 31.)"""
    from torchrl.objectives import DreamerV3ModelLoss

    from mist_torchrl.world_model.denoised import DenoisedLayout, DenoisedPrior, LatentView, PartedDreamerV3ModelLoss
    from mist_torchrl.world_model.repo import PartHead, PartImaginationPrior

    torch.manual_seed(0)
    stock = make_agent(agent_spec(env, dreamer=dict(DEBUG_DREAMER)))
    prior = stock.prior_net
    layout = DenoisedLayout(num_categoricals=prior.num_categoricals, num_classes=prior.num_classes,
                            rnn_hidden_dim=prior.rnn_hidden_dim, parts=("x",))
    sizes = {"hidden_dim": DEBUG_DREAMER["hidden_dim"], "unimix": prior.unimix,
             "recurrent_model": DEBUG_DREAMER.get("recurrent_model", "block_gru"),
             "num_blocks": DEBUG_DREAMER.get("num_blocks", 8), "norm_eps": DEBUG_DREAMER.get("norm_eps", 1e-4)}
    one = DenoisedPrior(layout=layout, action_dim=int(prior.action_shape[-1]), reads={"x": ((), True)}, **sizes)
    one.priors["x"].load_state_dict(prior.state_dict())
    state, belief = torch.rand(4, stock.state_dim), torch.randn(4, stock.belief_dim)
    action = torch.rand(4, int(prior.action_shape[-1])) * 2 - 1
    torch.testing.assert_close(one._update_belief(state, belief, action), prior._update_belief(state, belief, action))
    for ours, theirs in zip(one._belief_and_logits(state, belief, action), prior._belief_and_logits(state, belief, action)):
        torch.testing.assert_close(ours, theirs)
    torch.manual_seed(1)
    imagined = PartImaginationPrior(one, part="x")(state, belief, action)
    torch.manual_seed(1)
    for ours, theirs in zip(imagined, prior(state, belief, action)):  # the same draw of the next state
        torch.testing.assert_close(ours, theirs)
    reward_net = stock.loss.model_loss.world_model.module[4].module
    torch.testing.assert_close(PartHead(reward_net, layout)(state, belief), reward_net(state, belief))
    view = LatentView(layout, parts="x")(TensorDict({keys.STATE: state, keys.BELIEF: belief}, [4]))
    assert torch.equal(view["actor_state"], state) and torch.equal(view["actor_belief"], belief)

    stock_loss = stock.loss.model_loss
    common = {k: getattr(stock_loss, k) for k in (
        "lambda_kl", "lambda_reco", "lambda_reward", "lambda_continue", "lambda_dynamic", "lambda_representation",
        "unimix", "continue_target_scale", "reco_loss", "reco_symlog", "reward_two_hot", "num_reward_bins")}
    sample = _sample(stock, env)
    for free in (0.0, 1.0):
        losses = []
        for loss in (DreamerV3ModelLoss(stock_loss.world_model, kl_mode="separate", free_bits=free, **common),
                     PartedDreamerV3ModelLoss(stock_loss.world_model, layout=layout, part_weights={"x": 1.0},
                                              free_nats={"x": free}, kl_mode="separate", **common)):
            loss.set_keys(pixels=stock.obs_key, reco_pixels="reco_" + stock.obs_key)
            torch.manual_seed(2)
            losses.append(loss(sample.clone())[0])
        theirs, ours = losses
        for key in ("loss_model_dynamic", "loss_model_representation", "loss_model_reward", "loss_model_reco"):
            torch.testing.assert_close(ours.get(key), theirs.get(key))
        assert float(theirs.get("loss_model_dynamic")) >= free  # the free nats bind where the KL is under them
