import pytest
import torch
from torchrl.modules import RSSMPosteriorV3, RSSMPriorV3

from mist_torchrl.envs import make_env
from mist_torchrl.world_model import latent_blocks, make_dreamer_v3, make_independent_blocks
from mist_torchrl.world_model.blocks import make_block_dependencies

K, C, NC, H, E = 4, 4, 3, 8, 5


def _pair(blocks=K):
    prior = RSSMPriorV3(action_shape=(2,), action_dim=2, hidden_dim=8, rnn_hidden_dim=H, num_categoricals=C,
                        num_classes=NC, recurrent_model="block_gru", num_blocks=blocks)
    posterior = RSSMPosteriorV3(hidden_dim=8, num_categoricals=C, num_classes=NC, rnn_hidden_dim=H, obs_embed_dim=E,
                                use_rms_norm=True)
    return prior, posterior


def _cross_block(jacobian, out_blocks, in_blocks):
    return jacobian[out_blocks[:, None] != in_blocks[None, :]]


def test_blocks_evolve_independently():
    torch.manual_seed(0)
    prior, posterior = _pair()
    make_independent_blocks(prior, posterior, num_blocks=K)
    z, h, a, e = torch.randn(C * NC), torch.randn(H), torch.randn(2), torch.randn(E)
    zb, hb = latent_blocks(state_dim=C * NC, belief_dim=H, num_blocks=K).split([C * NC, H])
    dh_dz, dh_dh = torch.autograd.functional.jacobian(lambda z, h: prior(z[None], h[None], a[None])[2][0], (z, h))
    prior_logits = torch.autograd.functional.jacobian(
        lambda h: prior._belief_and_logits(z[None], h[None], a[None])[0].flatten(), h)
    post_logits = torch.autograd.functional.jacobian(lambda h: posterior._logits(h[None], e[None]).flatten(), h)
    for jac, out_b, in_b in ((dh_dz, hb, zb), (dh_dh, hb, hb), (prior_logits, zb, hb), (post_logits, zb, hb)):
        assert (_cross_block(jac, out_b, in_b) == 0).all()
        assert jac[out_b[:, None] == in_b[None, :]].abs().sum() > 0  # within a block, it does depend
    # every block still reads the whole observation embedding and the action
    d_post_de = torch.autograd.functional.jacobian(lambda e: posterior._logits(h[None], e[None]).flatten(), e)
    assert (d_post_de.abs().sum(1) > 0).all()


def test_block_dependencies_follow_the_reads_matrix():
    """Blocks 0-1 read only themselves; blocks 2-3 read every block: nothing of 2-3 reaches 0-1."""
    torch.manual_seed(0)
    prior, posterior = _pair()
    reads = torch.ones(K, K, dtype=torch.bool)
    reads[:2, 2:] = False
    make_block_dependencies(prior, posterior, reads=reads)
    zb, hb = latent_blocks(state_dim=C * NC, belief_dim=H, num_blocks=K).split([C * NC, H])
    z, h, a, e = torch.randn(C * NC), torch.randn(H), torch.randn(2), torch.randn(E)
    dh_dz, dh_dh = torch.autograd.functional.jacobian(lambda z, h: prior(z[None], h[None], a[None])[2][0], (z, h))
    d_post = torch.autograd.functional.jacobian(lambda h: posterior._logits(h[None], e[None]).flatten(), h)
    for jac, out_b, in_b in ((dh_dz, hb, zb), (dh_dh, hb, hb), (d_post, zb, hb)):
        assert (jac[(out_b[:, None] < 2) & (in_b[None, :] >= 2)] == 0).all()  # 2-3 never reach 0-1
        assert jac[(out_b[:, None] >= 2) & (in_b[None, :] < 2)].abs().sum() > 0  # 2-3 do read 0-1
    with pytest.raises(ValueError, match="true diagonal"):
        make_block_dependencies(*_pair(), reads=~torch.eye(K, dtype=torch.bool))


def test_bad_sizes_name_the_field():
    prior, posterior = _pair(blocks=2)
    with pytest.raises(ValueError, match="num_blocks=4"):
        make_independent_blocks(prior, posterior, num_blocks=4)
    prior = RSSMPriorV3(action_shape=(2,), action_dim=2, hidden_dim=8, rnn_hidden_dim=6, num_categoricals=3,
                        num_classes=2, recurrent_model="block_gru", num_blocks=2)
    _, posterior = _pair()
    with pytest.raises(ValueError, match="num_categoricals=3"):
        make_independent_blocks(prior, posterior, num_blocks=2)


def test_independent_blocks_train_through_torchrl_losses():
    torch.manual_seed(0)
    env = make_env("factored", task="default", num_envs=3)
    parts = make_dreamer_v3(obs_key="observation", obs_shape=(32,), action_spec=env.action_spec, hidden_dim=16,
                            rnn_hidden_dim=16, num_categoricals=4, num_classes=4, obs_embed_dim=16, num_blocks=4,
                            imagination_horizon=3, independent_blocks=True)
    assert parts.latent_blocks.tolist() == [0] * 4 + [1] * 4 + [2] * 4 + [3] * 4 + [0] * 4 + [1] * 4 + [2] * 4 + [3] * 4
    sample = env.rollout(8)
    sample.update(parts.sample_template(3, 8))
    loss = sum(v for k, v in parts.loss(sample).items() if k.startswith("loss_"))
    loss.backward()
    weight = next(m for m in parts.loss.modules() if isinstance(m, RSSMPriorV3)).rnn.belief_projection[0]
    original = weight.parametrizations.weight.original
    assert original.grad is not None
    assert (original.grad[weight.parametrizations.weight[0].mask == 0] == 0).all()  # masked weights never learn
    assert original.grad.abs().sum() > 0
