"""The reward adversary on the rest of the latent (``mist.adversary``, after TIA): the reversed gradient of
``MistStructureLoss.adversary_terms``, its wiring in ``MistDreamerV3Loss`` (the live posterior reaches the encoder),
the direction of the world model's step, growth, and the library's refusals (the recipe's are in
tests/test_recipe.py::test_bad_input_one_line_before_compute)."""

from __future__ import annotations

import pytest
import torch
from agents import DEBUG_DREAMER, MIST_LOSS, MIST_STRUCTURE
from test_denoised import _sample

from mist_torchrl.agent import agent_spec, make_agent
from mist_torchrl.envs import EnvFactory
from mist_torchrl.structure import MistStructure, MistStructureLoss


@pytest.fixture(scope="module")
def env():
    env = EnvFactory(suite="factored", task="default")(num_envs=2, seed=0)
    yield env
    env.close()


def _agent(env, weight: float, **dreamer):
    """A debug agent with the adversary at ``weight``, every other gate closed (a fresh mask opens all: nothing is
    left for the adversary) and the head's weights drawn (its last layer starts at zero)."""
    structure = {**MIST_STRUCTURE, "reward_adversary": True}
    loss = {**MIST_LOSS, "total_steps": 100, "adversary_weight": weight}
    parts = make_agent(agent_spec(env, dreamer={**DEBUG_DREAMER, **dreamer}, structure=structure, structure_loss=loss))
    with torch.no_grad():
        parts.structure.mask.b_gate[1::2] = -5.0
        for p in parts.structure.adversary_head.parameters():
            p.normal_(0, 0.3)
    return parts


def _structure_loss(weight: float) -> MistStructureLoss:
    structure = MistStructure(state_dim=6, belief_dim=4, action_dim=2, gate="coordinate", hidden_dim=16,
                              reward_adversary=True)
    with torch.no_grad():  # coordinates 0-4 open, 5-9 closed
        structure.mask.b_gate.copy_(torch.tensor([1.0] * 5 + [-1.0] * 5))
        for p in structure.adversary_head.parameters():  # a head that reads its input (outscale 0 starts it blind)
            p.normal_(0, 0.3)
    return MistStructureLoss(structure, total_steps=10, adversary_weight=weight)


def test_adversary_terms_reverse_and_scale_the_gradient_reaching_the_latent():
    """The head gets the NLL's own gradient; the latent gets ``-weight`` times it, and nothing at open coordinates."""
    torch.manual_seed(0)
    loss = _structure_loss(2.5)
    s = loss.structure
    state, belief = torch.randn(8, 6, requires_grad=True), torch.randn(8, 4, requires_grad=True)
    reward = torch.randn(8, 1)
    terms = loss.adversary_terms(state, belief, reward)
    head = list(s.adversary_head.parameters())
    got = torch.autograd.grad(terms["loss_mist_adversary"], [state, belief, *head])
    # The same NLL without the reversal.
    closed = torch.tensor([0.0] * 5 + [1.0] * 5)
    nll = s.two_hot.loss(s.adversary_head(torch.cat([state, belief], -1) * closed), reward).mean()
    plain = torch.autograd.grad(nll, [state, belief, *head])
    assert torch.allclose(terms["mist_adversary_nll"], nll)
    torch.testing.assert_close(got[0], -2.5 * plain[0])
    torch.testing.assert_close(got[1], -2.5 * plain[1])
    for g, p in zip(got[2:], plain[2:]):
        torch.testing.assert_close(g, p)
    assert got[0][:, :5].abs().max() == 0 and got[0][:, 5:].abs().max() > 0  # open coordinates: no gradient
    assert got[1].abs().max() > 0


def test_the_adversary_needs_its_head_and_a_mask():
    plain = MistStructure(state_dim=6, belief_dim=4, action_dim=2)
    with pytest.raises(ValueError, match=r"adversary_weight=1.0 needs MistStructure\(reward_adversary=True\)"):
        MistStructureLoss(plain, adversary_weight=1.0)
    open_gate = MistStructure(state_dim=6, belief_dim=4, action_dim=2, use_mask=False, reward_adversary=True)
    with pytest.raises(ValueError, match="use_mask=False"):
        MistStructureLoss(open_gate, adversary_weight=1.0)
    with pytest.raises(ValueError, match="adversary_weight must be a finite number >= 0, got -1"):
        MistStructureLoss(open_gate, adversary_weight=-1)


def _encoder_grads(parts, sample, key: str) -> dict[str, torch.Tensor]:
    out = parts.loss(sample)
    params = dict(parts.encoder.named_parameters())
    grads = torch.autograd.grad(out[key], list(params.values()), allow_unused=True)
    return {n: torch.zeros_like(p) if g is None else g for (n, p), g in zip(params.items(), grads)}


@pytest.mark.parametrize("latent", ["stock", "repo", "denoised"])
def test_the_wired_adversary_reaches_the_encoder_in_proportion_to_its_weight(env, latent):
    """In the full loss the adversary's term reaches the encoder (through the live posterior; on a parted latent
    through the part the structure reads), scaled by the weight; its head's gradient does not depend on the weight.
    Fails if the posterior it reads is detached."""
    grads, heads = {}, {}
    options = {} if latent == "stock" else {"latent": latent, latent: {}}
    for weight in (1.0, 3.0):
        torch.manual_seed(0)
        parts = _agent(env, weight, **options)
        torch.manual_seed(1)
        sample = _sample(parts, env)
        out = parts.loss(sample)
        assert {"loss_mist_adversary", "mist_adversary_nll"} <= set(out.keys())
        grads[weight] = _encoder_grads(parts, sample, "loss_mist_adversary")
        head = list(parts.structure.adversary_head.parameters())
        torch.manual_seed(1)
        heads[weight] = torch.autograd.grad(parts.loss(sample)["loss_mist_adversary"], head)
    total = sum(g.abs().sum() for g in grads[1.0].values())
    assert total > 0
    for name in grads[1.0]:
        torch.testing.assert_close(grads[3.0][name], 3.0 * grads[1.0][name], rtol=1e-4, atol=1e-7)
    for a, b in zip(heads[1.0], heads[3.0]):
        torch.testing.assert_close(a, b)


def test_a_step_along_the_world_models_gradient_raises_the_adversarys_nll(env):
    """The world model moves to make the head fail: a small step of the encoder and RSSM along the adversary term's
    gradient (the head held) raises the head's NLL on the same batch. Fails with the sign of the reversal flipped."""
    torch.manual_seed(0)
    parts = _agent(env, 1.0, replay_value_loss_weight=0.0)  # detach_output is off for the adversary all the same
    torch.manual_seed(1)
    sample = _sample(parts, env, batch=4, time=8)
    world = [p for n, p in parts.loss.model_loss.named_parameters() if p.requires_grad]
    torch.manual_seed(2)
    before = parts.loss(sample)
    grads = torch.autograd.grad(before["loss_mist_adversary"], world, allow_unused=True)
    with torch.no_grad():
        for p, g in zip(world, grads):
            if g is not None:
                p.sub_(1e-3 * g)  # gradient descent on the loss the world model sees: -weight x the NLL
    torch.manual_seed(2)
    after = parts.loss(sample)
    assert after["mist_adversary_nll"] > before["mist_adversary_nll"]


def test_growth_keeps_the_adversary(env):
    """A grown agent's adversary reads the old coordinates as before (the new ones enter at zero weight)."""
    from mist_torchrl.world_model import grow_latent

    torch.manual_seed(0)
    parts = _agent(env, 1.0)
    grown = grow_latent(parts, grow=DEBUG_DREAMER["num_classes"], seed=0).parts
    rest = torch.randn(5, parts.state_dim + parts.belief_dim)
    wide = torch.cat([rest[:, :parts.state_dim], torch.randn(5, DEBUG_DREAMER["num_classes"]),
                      rest[:, parts.state_dim:]], -1)
    torch.testing.assert_close(grown.structure.adversary_logits(wide), parts.structure.adversary_logits(rest))
    assert grown.loss.structure_loss.adversary_weight == 1.0
