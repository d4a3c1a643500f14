
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import DreamerV3MLP, RSSMPosteriorV3, RSSMPriorV3, RSSMRolloutV3, SymExpTwoHot
from torchrl.objectives import DreamerV3ModelLoss

from mist_torchrl.envs import make_env
from mist_torchrl.structure import MaskedFeatures, MistStructure, MistStructureLoss, cosine_schedule
from mist_torchrl.training.replay import replay_keys
from mist_torchrl.world_model import make_dreamer_v3


def test_cosine_schedule_matches_paper():
    assert cosine_schedule(0.05, 0.0, 1.0, delay=0.1) == 0.0
    assert cosine_schedule(1.0, 0.0, 1.0, delay=0.1) == pytest.approx(1.0)
    assert cosine_schedule(0.55, 0.0, 1.0, delay=0.1) == pytest.approx(0.5)
    assert cosine_schedule(0.5, 1.0, 0.2) == pytest.approx(0.6)  # decreasing branch
    assert cosine_schedule(0.35, 0.0, 1.0, delay=0.1, until=0.6) == pytest.approx(0.5)  # a shorter window
    assert cosine_schedule(0.8, 0.0, 1.0, delay=0.1, until=0.6) == 1.0  # held at the end value after it
    values = [cosine_schedule(p / 20, 0.0, 2.0, delay=0.1) for p in range(21)]
    assert values == sorted(values)
    # a tensor progress (what a compiled step reads) gives the float schedule's values, as a tensor
    for window in ({"delay": 0.1}, {"delay": 0.1, "until": 0.6}, {"delay": 0.6, "until": 0.6}):
        for start, end in ((0.0, 1.0), (1.0, 0.2)):
            for p in (0.0, 0.05, 0.35, 0.6, 0.8, 1.0):
                got = cosine_schedule(torch.tensor(p, dtype=torch.float64), start, end, **window)
                assert isinstance(got, torch.Tensor) and got.dtype == torch.float64
                assert got.item() == pytest.approx(cosine_schedule(p, start, end, **window), abs=1e-12)


def test_structure_loss_compiles_once_for_every_progress():
    """Inside torch.compile the MI and sparsity weights are tensors of the progress buffer: moving the progress
    (the recipe does it every update) recompiles nothing. With float weights every new progress value failed a
    guard (``sparsity_weight == 0.41...``) and recompiled, up to dynamo's recompile limit."""
    torch._dynamo.reset()
    structure = MistStructure(state_dim=3, belief_dim=3, action_dim=1, hidden_dim=16, mine_hidden=16)
    loss = MistStructureLoss(structure, mi_weight_end=0.1, sparsity_end=1.0, schedule_start=0.1, schedule_end=0.9)
    batch = _synthetic(32)
    step = torch.compile(lambda td: loss(td)["loss_mist_sparsity"], backend="eager")
    eager = {}
    for p in (0.3, 0.3):  # the first calls flip one-time flags (the descriptor check, the progress warning)
        loss.set_progress(p)
        step(batch)
    with torch._dynamo.config.patch(error_on_recompile=True):
        for p in (0.5, 0.7, 0.95):
            loss.set_progress(p)
            eager[p] = step(batch)
    with torch.no_grad():
        for p, compiled in eager.items():
            loss.set_progress(p)
            assert torch.allclose(compiled, loss(batch)["loss_mist_sparsity"], rtol=1e-6)  # the weights moved
    assert not torch.allclose(eager[0.5], eager[0.95])


def test_stock_torchrl_dreamer_plus_mist_loss_in_a_few_lines():
    """A TorchRL user's DreamerV3 world model, plus the MIST structure loss."""
    S, H, E, A = 16, 8, 8, 2
    prior = RSSMPriorV3(action_shape=(A,), hidden_dim=8, rnn_hidden_dim=H, num_categoricals=4, num_classes=4,
                        action_dim=A)
    posterior = RSSMPosteriorV3(hidden_dim=8, rnn_hidden_dim=H, num_categoricals=4, num_classes=4, obs_embed_dim=E)
    encoder = torch.nn.Linear(5, E)
    world_model = TensorDictSequential(
        TensorDictModule(encoder, in_keys=[("next", "observation")], out_keys=[("next", "encoded_latents")]),
        RSSMRolloutV3(
            TensorDictModule(prior, in_keys=["state", "belief", "action"],
                             out_keys=[("next", "prior_logits"), ("next", "state"), ("next", "belief")]),
            TensorDictModule(posterior, in_keys=[("next", "belief"), ("next", "encoded_latents")],
                             out_keys=[("next", "posterior_logits"), ("next", "state")]),
        ),
        TensorDictModule(DreamerV3MLP(S + H, 5, depth=1, num_cells=8), in_keys=[("next", "state"), ("next", "belief")],
                         out_keys=[("next", "reco_pixels")]),
        TensorDictModule(DreamerV3MLP(S + H, 255, depth=1, num_cells=8), in_keys=[("next", "state"), ("next", "belief")],
                         out_keys=[("next", "reward_logits")]),
        TensorDictModule(SymExpTwoHot(255), in_keys=[("next", "reward_logits")], out_keys=[("next", "reward")]),
    )
    model_loss = DreamerV3ModelLoss(world_model)
    model_loss.set_keys(pixels="observation")
    sample = TensorDict({"state": torch.zeros(3, 6, S), "belief": torch.zeros(3, 6, H), "action": torch.randn(3, 6, A),
                         "next": {"observation": torch.randn(3, 6, 5), "reward": torch.randn(3, 6, 1)}}, [3, 6])

    # --- the few lines a user adds ---
    structure = MistStructure(state_dim=S, belief_dim=H, action_dim=A, hidden_dim=16)
    mist_loss = MistStructureLoss(structure)
    mist_loss.set_keys(reward=("next", "true_reward"))  # DreamerV3ModelLoss keeps the true reward there
    mist_loss.set_progress(0.5)
    model_terms, posterior = model_loss(sample)
    mist_terms = mist_loss(posterior)
    # ---------------------------------

    structure_total = sum(v for k, v in mist_terms.items() if k.startswith("loss_"))
    structure_total.backward()
    assert structure.mask.b_gate.grad is not None and structure.mask.b_gate.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in structure.mine.parameters())
    assert all(p.grad is None for p in encoder.parameters())  # structure losses never reach the encoder
    assert all(p.grad is None for p in prior.parameters())
    assert set(mist_terms.keys()) >= {"loss_mist_sufficiency", "loss_mist_mi", "loss_mist_sparsity",
                                      "mist_mi_estimate", "mist_active_fraction"}
    with pytest.raises(ValueError):
        mist_loss.set_keys(rewrd="x")


def _synthetic(n=2048):
    latent = torch.randn(n, 1, 6)
    reward = -(latent[..., 0:1] - latent[..., 1:2]).abs()  # reads coordinates 0 and 1 only
    return TensorDict({("next", "state"): latent[..., :3], ("next", "belief"): latent[..., 3:],
                       "action": torch.zeros(n, 1, 1), ("next", "reward"): reward}, [n, 1])


def _train(loss, batch, *, steps: int, lr: float = 3e-3) -> None:
    """Adam on every structure parameter, the schedules running over ``steps`` updates."""
    opt = torch.optim.Adam(loss.structure.parameters(), lr=lr)
    for step in range(steps):
        loss.set_progress(step / steps)
        terms = loss(batch())
        opt.zero_grad()
        sum(v for k, v in terms.items() if k.startswith("loss_")).backward()
        opt.step()


def test_mask_keeps_reward_coordinates_and_drops_distractors():
    torch.manual_seed(0)
    structure = MistStructure(state_dim=3, belief_dim=3, action_dim=1, hidden_dim=64, mine_hidden=32)
    loss = MistStructureLoss(structure, mi_weight_end=0.0, sparsity_end=0.5, schedule_start=0.0)
    _train(loss, lambda: _synthetic(256), steps=600)
    batch = _synthetic(4096)
    _, gate = structure.masked(batch["next", "state"], batch["next", "belief"])
    open_fraction = gate.reshape(-1, 6).mean(0)
    assert (open_fraction[:2] > 0.8).all(), open_fraction  # the gate also reads |s|: small values close it
    assert (open_fraction[2:] < 0.15).all(), open_fraction


def test_block_gate_opens_or_closes_whole_blocks():
    torch.manual_seed(0)
    groups = torch.tensor([0, 0, 1, 1, 2, 2])  # the reward reads coordinates 0 and 1: block 0
    structure = MistStructure(state_dim=3, belief_dim=3, action_dim=1, hidden_dim=64, mine_hidden=16, gate="block",
                              groups=groups)
    loss = MistStructureLoss(structure, mi_weight_end=0.0, sparsity_end=0.3, schedule_start=0.0)
    _train(loss, lambda: _synthetic(256), steps=300)
    _, gate = structure.masked(torch.randn(5, 3), torch.randn(5, 3))
    assert gate[0].tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 0.0], gate[0]
    assert (gate == gate[0]).all()  # input-independent
    with pytest.raises(ValueError, match="needs groups"):
        MistStructure(state_dim=3, belief_dim=3, action_dim=1, gate="block")


def _drifting(n=256, t=6):
    """Reward r_t sits in coordinate 0; coordinate 1 is its per-sequence drift (r_{t+1} = r_t + v)."""
    v = torch.rand(n, 1, 1) * 2 - 1
    r0 = torch.randn(n, 1, 1)
    reward = r0 + v * torch.arange(t).view(1, t, 1)
    latent = torch.cat([reward, v.expand(n, t, 1), torch.randn(n, t, 4)], -1)
    return TensorDict({("next", "state"): latent[..., :3], ("next", "belief"): latent[..., 3:],
                       "action": torch.zeros(n, t, 1), ("next", "reward"): reward}, [n, t])


def _open_after_training(horizon: int) -> torch.Tensor:
    torch.manual_seed(0)
    structure = MistStructure(state_dim=3, belief_dim=3, action_dim=1, hidden_dim=64, mine_hidden=16,
                              gate="coordinate", masked_dynamics=horizon > 1)
    loss = MistStructureLoss(structure, mi_weight_end=0.0, sparsity_end=0.3, schedule_start=0.0,
                             sufficiency_horizon=horizon)
    _train(loss, lambda: _drifting(128), steps=300)
    return structure.mask.b_gate.detach() > 0


def test_multi_step_sufficiency_keeps_what_moves_the_reward():
    """One-step sufficiency is met by the coordinate holding the reward; rewards ahead need its drift."""
    one_step, multi_step = _open_after_training(1), _open_after_training(3)
    assert one_step[0] and not one_step[1:].any(), one_step
    assert multi_step[:2].all() and not multi_step[2:].any(), multi_step
    with pytest.raises(ValueError, match="masked_dynamics"):
        MistStructureLoss(MistStructure(state_dim=3, belief_dim=3, action_dim=1), sufficiency_horizon=2)
    with pytest.raises(ValueError, match="sufficiency_horizon"):
        MistStructureLoss(MistStructure(state_dim=3, belief_dim=3, action_dim=1), sufficiency_horizon=0)


def test_ablation_switches():
    structure = MistStructure(state_dim=3, belief_dim=3, action_dim=1, use_mask=False)
    batch = _synthetic(32)
    masked, gate = structure.masked(batch["next", "state"], batch["next", "belief"])
    assert torch.equal(masked, torch.cat([batch["next", "state"], batch["next", "belief"]], -1))
    assert (gate == 1).all()
    terms = MistStructureLoss(structure, lambda_sufficiency=0.0)(batch)
    assert terms["loss_mist_sufficiency"] == 0 and terms["loss_mist_sparsity"] == 0
    with pytest.raises(ValueError, match="lambda_sufficiency"):
        MistStructureLoss(structure, lambda_sufficiency=-1.0)
    with pytest.raises(ValueError, match="schedule_end must be in"):
        MistStructureLoss(structure, schedule_start=0.5, schedule_end=0.5)
    with pytest.raises(ValueError, match=r"cover='z' is out of range: valid choices: both, belief, state"):
        MistStructure(state_dim=3, belief_dim=3, action_dim=1, cover="z")


def test_policy_and_value_read_only_masked_latent_and_never_train_the_mask():
    env = make_env("factored", task="default", num_envs=1)
    structure = MistStructure(state_dim=16, belief_dim=16, action_dim=2, hidden_dim=16)
    parts = make_dreamer_v3(obs_key="observation", obs_shape=(32,), action_spec=env.action_spec, hidden_dim=16,
                            rnn_hidden_dim=16, num_categoricals=4, num_classes=4, obs_embed_dim=16, num_blocks=4,
                            imagination_horizon=3, structure_loss=MistStructureLoss(structure))
    assert isinstance(parts.actor[0].module, MaskedFeatures)
    assert parts.actor[1].in_keys == ["mist_state", "mist_belief"]
    # The actor (hence the policy) owns the mask, so weight syncs carry it; the value only reads it
    # (its slow target copy must not get a mask of its own). Neither ever trains it (below).
    assert any(p is structure.mask.b_gate for p in parts.actor.parameters())
    assert not any(p is structure.mask.b_gate for p in parts.value.parameters())
    with torch.no_grad():
        structure.mask.b_gate.fill_(-10.0)  # close every gate: the actor must then ignore the latent
    td = TensorDict({"state": torch.randn(5, 16), "belief": torch.randn(5, 16)}, [5])
    parts.actor(td)
    assert torch.allclose(td["loc"], td["loc"][:1].expand_as(td["loc"]))
    actor_terms, _ = parts.loss.actor_loss(TensorDict({"state": torch.randn(4, 16), "belief": torch.randn(4, 16)}, [4]))
    actor_terms["loss_actor"].backward()
    assert structure.mask.b_gate.grad is None


def test_imagined_rewards_come_from_the_world_model_head_and_never_train_the_structure():
    env = make_env("factored", task="default", num_envs=1)
    structure = MistStructure(state_dim=16, belief_dim=16, action_dim=2, hidden_dim=16)
    with torch.no_grad():
        for p in structure.reward_head.parameters():
            p.normal_(0, 0.1)
    parts = make_dreamer_v3(obs_key="observation", obs_shape=(32,), action_spec=env.action_spec, hidden_dim=16,
                            rnn_hidden_dim=16, num_categoricals=4, num_classes=4, obs_embed_dim=16, num_blocks=4,
                            imagination_horizon=3, structure_loss=MistStructureLoss(structure))
    reward_net = parts.world_model[4].module  # the world model's own reward head
    imagined = list(parts.imagination_env.modules())
    assert any(m is reward_net for m in imagined)
    assert not any(m is structure.reward_head for m in imagined)
    actor_terms, _ = parts.loss.actor_loss(TensorDict({"state": torch.randn(4, 16), "belief": torch.randn(4, 16)}, [4]))
    actor_terms["loss_actor"].backward()
    assert all(p.grad is None for p in structure.parameters())  # neither the masked reward head nor the mask
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in parts.actor.parameters())


def test_frozen_mask_is_reused_only_for_the_same_unchanged_latent():
    import copy

    torch.manual_seed(0)
    structure = MistStructure(state_dim=3, belief_dim=3, action_dim=1)
    z, h = torch.randn(4, 3, requires_grad=True), torch.randn(4, 3)
    first, _ = structure.masked(z, h, frozen=True)
    again, _ = structure.masked(z, h, frozen=True)
    assert again is first  # two frozen readers of one latent share one mask pass
    (first.sum() + 2 * again.sum()).backward()
    masked, gate = structure.mask(torch.cat([z, h], -1))
    assert torch.equal(first, masked)  # frozen calls give the trained mask's values
    # ... and the exact derivative gate * exp(r_mag) (no straight-through term: b_gate is not trained here)
    assert torch.allclose(z.grad, 3 * (gate * structure.mask.r_mag.exp())[:, :3])
    assert structure.mask.b_gate.grad is None  # frozen: the mask's weights never learn here
    with torch.no_grad():
        structure.mask.b_mag.add_(1.0)  # an optimizer step
    assert not torch.equal(structure.masked(z, h, frozen=True)[0], first)
    assert structure.masked(z.detach().clone(), h, frozen=True)[0] is not first  # another tensor
    copy.deepcopy(structure)  # the cached graph is never copied


def test_task_descriptor_reaches_mine_and_the_replay_keys():
    env = make_env("factored", task="default", num_envs=2)
    structure = MistStructure(state_dim=16, belief_dim=16, action_dim=2, hidden_dim=16, task_dim=5)
    parts = make_dreamer_v3(obs_key="observation", obs_shape=(32,), action_spec=env.action_spec, hidden_dim=16,
                            rnn_hidden_dim=16, num_categoricals=4, num_classes=4, obs_embed_dim=16, num_blocks=4,
                            imagination_horizon=2, structure_loss=MistStructureLoss(structure, use_task=True))
    assert "task" in parts.loss.in_keys  # the stepper keeps only in_keys of a replay sample
    assert "task" in replay_keys(parts.loss) and "state" not in replay_keys(parts.loss)  # so does the replay buffer
    sample = env.rollout(6)
    sample.update(parts.sample_template(2, 6))
    sample.set("task", torch.randn(5).expand(2, 6, 5).clone())
    terms = parts.loss(sample)
    terms["loss_mist_mi"].backward()
    first = structure.mine.statistics.net[0].weight
    assert first.shape[1] == 32 + 5 + 1 and first.grad[:, 32:37].abs().sum() > 0  # MINE read the 5-dim descriptor
    with pytest.raises(KeyError, match="task descriptor"):
        parts.loss(sample.exclude("task"))
