"""Minimality: the registered mask, the MI term and the probes (issue: minimal in fact)."""

import copy

import pytest
import torch
from tensordict import TensorDict
from test_structure_loss import _train

from mist_torchrl.envs import make_env
from mist_torchrl.evaluation.probes import probe_r2
from mist_torchrl.structure import MistStructure, MistStructureLoss
from mist_torchrl.world_model import make_dreamer_v3

SIZES = {"hidden_dim": 16, "rnn_hidden_dim": 16, "num_categoricals": 4, "num_classes": 4, "obs_embed_dim": 16,
         "num_blocks": 4, "imagination_horizon": 2}


def _parts(env, **kwargs):
    structure = MistStructure(state_dim=16, belief_dim=16, action_dim=2, hidden_dim=16)
    return make_dreamer_v3(obs_key="observation", obs_shape=(32,), action_spec=env.action_spec,
                           structure_loss=MistStructureLoss(structure), **SIZES, **kwargs), structure


def test_paper_path_structure_terms_never_reach_encoder_or_rssm():
    """Fed a posterior that still carries its graph, the structure loss trains only its own networks."""
    torch.manual_seed(0)
    env = make_env("factored", task="default", num_envs=2)
    parts, structure = _parts(env)
    sample = env.rollout(6)
    sample.update(parts.sample_template(2, 6))
    model_loss = parts.loss.model_loss
    out = model_loss.world_model(sample.clone().rename_key_(("next", "reward"), ("next", "true_reward")))
    assert out["next", "state"].requires_grad and out["next", "belief"].requires_grad  # a live graph
    structure_loss = parts.loss.structure_loss
    structure_loss.set_keys(reward=("next", "true_reward"))
    structure_loss.set_progress(0.6)  # MI and sparsity weights > 0
    terms = structure_loss(out)
    sum(v for k, v in terms.items() if k.startswith("loss_")).backward()
    world = [p for p in model_loss.parameters()]
    assert world and all(p.grad is None or p.grad.abs().sum() == 0 for p in world)
    assert structure.mask.b_gate.grad.abs().sum() > 0


def test_a_copied_policy_picks_up_a_mask_update():
    torch.manual_seed(0)
    env = make_env("factored", task="default", num_envs=2)
    parts, structure = _parts(env)
    names = set(dict(parts.policy.named_parameters()))
    assert any(name.endswith("mask.b_gate") for name in names)  # the policy owns the mask's weights
    worker = copy.deepcopy(parts.policy)  # what a multi-process collector does
    td = TensorDict({"state": torch.rand(5, 16), "belief": torch.rand(5, 16) + 0.5}, [5])
    before = worker.actor.module[0](td.clone())["mist_belief"]  # the mask module, first in the actor
    assert before.abs().sum() > 0
    with torch.no_grad():
        structure.mask.b_gate.fill_(-10.0)  # close every gate in the learner's mask
    TensorDict.from_module(parts.policy).data.to_module(worker)  # TorchRL's weight sync
    after = worker.actor.module[0](td.clone())["mist_belief"]
    assert after.abs().sum() == 0
    assert any(k.endswith("mask.b_gate") for k in parts.policy.state_dict())


def test_a_constant_task_descriptor_does_not_zero_the_mi_term():
    torch.manual_seed(0)
    n = 512
    structure = MistStructure(state_dim=3, belief_dim=3, action_dim=1, hidden_dim=16, task_dim=4, mine_hidden=32)
    loss = MistStructureLoss(structure, use_task=True, mi_weight_start=0.0, mi_weight_end=0.0)
    optim = torch.optim.Adam(structure.parameters(), lr=3e-3)
    estimates = []
    for step in range(300):
        latent = torch.randn(n, 1, 6)
        reward = latent[..., :1] * 2.0
        batch = TensorDict({("next", "state"): latent[..., :3], ("next", "belief"): latent[..., 3:],
                            "action": torch.zeros(n, 1, 1), ("next", "reward"): reward,
                            "task": torch.ones(n, 1, 4)}, [n, 1])
        if step == 0:
            with pytest.warns(UserWarning, match="same in every sample"):
                terms = loss(batch)
        else:
            terms = loss(batch)
        optim.zero_grad()
        terms["loss_mist_mi"].backward()
        optim.step()
        estimates.append(float(terms["mist_mi_estimate"]))
    assert sum(estimates[-50:]) / 50 > 0.5  # I(latent; reward) is large; a task-only MI would be 0


def test_probe_is_robust_to_uninformative_coordinates():
    torch.manual_seed(0)
    episodes, steps = 48, 100
    informative = torch.randn(episodes * steps, 3)
    factors = torch.stack([informative[:, 0], informative[:, 1] * informative[:, 2]], -1)
    groups = torch.arange(episodes).repeat_interleave(steps)
    clean = probe_r2(informative, factors, names=["a", "ab"], groups=groups, steps=800)
    one_hot = torch.nn.functional.one_hot(torch.randint(8, (episodes * steps, 4)), 8).flatten(1).float()
    noisy = probe_r2(torch.cat([informative, one_hot], -1), factors, names=["a", "ab"], groups=groups, steps=800)
    assert clean["a"] > 0.95 and clean["ab"] > 0.8
    for name in clean:
        assert noisy[name] > clean[name] - 0.1, (name, clean[name], noisy[name])


def test_grouped_probe_does_not_read_a_static_factor_as_an_episode_label():
    """A factor independent of the latent, constant per episode: an ungrouped split leaks it."""
    torch.manual_seed(0)
    episodes, steps = 40, 100
    goal = torch.rand(episodes, 2).repeat_interleave(steps, 0)  # static, encoded (like goal_x, goal_y)
    size = torch.rand(episodes).repeat_interleave(steps)  # static distractor, not encoded
    latent = goal + 0.002 * torch.randn_like(goal)
    factors = torch.stack([goal[:, 0], size], -1)
    groups = torch.arange(episodes).repeat_interleave(steps)
    leaky = probe_r2(latent, factors, names=["goal", "size"], steps=600)
    grouped = probe_r2(latent, factors, names=["goal", "size"], steps=600, groups=groups)
    assert leaky["size"] > 0.5  # the episode label gives the distractor away
    assert grouped["size"] < 0.2 and grouped["goal"] > 0.9


def test_default_mask_settings_close_a_known_distractor():
    """The recipe's default structure weights and schedules on a latent whose coordinates 0 and 1 make
    the reward and whose other coordinates are distractors, with the input-independent gate.

    The default paper gate, ``1(|s| + b > 0)``, fails this: it ends with every distractor coordinate
    open on about half the samples (0.39-0.52 here), whenever ``|s|`` is large, because the
    straight-through sparsity gradient vanishes on saturated samples (see RESULTS.md)."""
    from conftest import ROOT
    from hydra import compose, initialize_config_dir
    GATE = "coordinate"

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose("config")
    m = cfg.mist
    assert m.enabled
    torch.manual_seed(0)
    structure = MistStructure(state_dim=3, belief_dim=5, action_dim=1, hidden_dim=64, mine_hidden=32, gate=GATE,
                              cover=m.cover)
    loss = MistStructureLoss(structure, lambda_sufficiency=m.sufficiency, mi_weight_end=m.mi_weight,
                             sparsity_end=m.sparsity, schedule_start=m.schedule_start, schedule_end=m.schedule_end)

    def batch(n=256):
        latent = torch.randn(n, 1, 8)
        latent[..., 6] = torch.rand(n, 1) * 2 - 1  # an irrelevant "lamp", uniform rather than Gaussian
        reward = -(latent[..., 0:1] - latent[..., 1:2]).abs()
        return TensorDict({("next", "state"): latent[..., :3], ("next", "belief"): latent[..., 3:],
                           "action": torch.zeros(n, 1, 1), ("next", "reward"): reward}, [n, 1])

    _train(loss, batch, steps=800, lr=m.lr)
    probe = batch(4096)
    _, gate = structure.masked(probe["next", "state"], probe["next", "belief"])
    open_fraction = gate.reshape(-1, 8).mean(0)
    assert (open_fraction[:2] > 0.7).all(), open_fraction
    assert (open_fraction[2:] < 0.2).all(), open_fraction
