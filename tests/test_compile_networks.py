"""``compile_networks`` (``optim.compile=networks`` / ``world_model``): which modules it compiles, and that an
update through them is the eager update.

These run dynamo with the ``aot_eager`` backend (AOTAutograd's graphs, eager kernels): seconds instead of
inductor's minute. Inductor itself is checked by the slow
``tests/test_recipe.py::test_compiled_learner_step_matches_the_eager_one_on_the_same_batches[networks]``.
"""

import agents
import pytest
import torch

from mist_torchrl.training import CheckedOptimizationStepper, compile_networks


@pytest.fixture(scope="module")
def setup():
    """The factored env of preset=debug with replay_buffer.batch_size envs, and two rollouts of seq_len steps."""
    B, T = 4, 16  # preset=debug: replay_buffer.batch_size, seq_len
    env = agents.env_factory()(num_envs=B, seed=0)
    torch.manual_seed(0)
    batches = [env.rollout(T) for _ in range(2)]
    yield env, batches
    env.close()


def _agent(env):
    """The recipe's learner on preset=debug (MIST on): its agent and its optimizer's stepper, from seed 0."""
    torch.manual_seed(0)
    parts = agents.agent(env, dreamer=agents.DEBUG_DREAMER)
    stepper = CheckedOptimizationStepper(parts.loss, agents.optimizer(parts, warmup_steps=10), parts.target_updater,
                                         compile_train_step=False, cudagraph=False)
    return parts, stepper


def test_each_network_compiles_once_and_the_state_dict_keeps_its_names(setup):
    env, _ = setup
    parts, _ = _agent(env)
    before = list(parts.loss.state_dict())
    names = compile_networks(parts.loss)
    assert list(parts.loss.state_dict()) == before
    for expected in ("model_loss.world_model.module.0",  # FirstObservationPosterior
                     "model_loss.world_model.module.2.rssm_prior", "model_loss.world_model.module.2.rssm_posterior",
                     "actor_loss.model_based_env.world_model",  # one imagined step
                     "structure_loss.structure.reward_head",  # a DreamerV3MLP the structure loss calls itself
                     "actor_loss.value_model.module.1"):  # kept out of the loss's submodules (swapped parameters)
        assert expected in names, (expected, names)
    assert not [n for n in names if any(n.startswith(f"{m}.") for m in names)], names  # none inside another
    assert len(set(names)) == len(names)
    for name in names:  # the value model is an attribute of the actor loss, not a submodule
        module = parts.loss
        for attr in name.split("."):
            module = getattr(module, attr)
        assert module._compiled_call_impl is not None, name

    parts, _ = _agent(env)
    names = compile_networks(parts.loss, world_model=True)
    assert "model_loss.world_model" in names
    assert not [n for n in names if n.startswith("model_loss.world_model.")], names

    parts, _ = _agent(env)  # losses: the world model's graph, and the imagination and value losses on top
    names = compile_networks(parts.loss, losses=True)
    assert {"model_loss.world_model", "actor_loss", "value_loss"} <= set(names), names
    assert "actor_loss.value_model.module.1" in names  # still compiled for the calls from outside the losses
    assert parts.loss._compiled_call_impl is None and parts.loss.model_loss._compiled_call_impl is None


@pytest.mark.parametrize("mode", ["networks", pytest.param("world_model", marks=pytest.mark.slow),  # 40-85 s
                                  pytest.param("losses", marks=pytest.mark.slow)])
def test_an_update_through_the_compiled_networks_is_the_eager_update(setup, mode):
    """Two updates of the recipe's learner (debug preset, MIST on) with the networks compiled and without, from one
    seed on the same batches: the same losses, gradients and weights, with graphs really built and none broken."""
    import torch._dynamo

    env, batches = setup
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    eager, eager_stepper = _agent(env)
    compiled, compiled_stepper = _agent(env)
    compile_networks(compiled.loss, world_model=mode == "world_model", losses=mode == "losses", backend="aot_eager")
    for i, batch in enumerate(batches):
        runs = []
        for parts, stepper in ((eager, eager_stepper), (compiled, compiled_stepper)):
            parts.loss.structure_loss.set_progress(0.3 + 0.1 * i)
            sample = batch.clone()
            sample.update(parts.sample_template(*batch.shape))
            torch.manual_seed(100 + i)
            losses = stepper.step(None, sample)
            runs.append((losses, {k: p.grad.clone() for k, p in parts.loss.named_parameters() if p.grad is not None}))
        (e_loss, e_grad), (c_loss, c_grad) = runs
        for key in (k for k in e_loss.keys() if isinstance(k, str) and k.startswith("loss_")):
            torch.testing.assert_close(c_loss[key], e_loss[key], rtol=1e-5, atol=1e-6, msg=f"{i} {key}")
        assert c_grad.keys() == e_grad.keys()
        for key, grad in e_grad.items():
            torch.testing.assert_close(c_grad[key], grad, rtol=1e-4, atol=1e-6, msg=f"{i} {key}")
    for (name, p), q in zip(compiled.loss.named_parameters(), eager.loss.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6, msg=name)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] >= 5
    assert not torch._dynamo.utils.counters["graph_break"], dict(torch._dynamo.utils.counters["graph_break"])
    torch._dynamo.reset()


def test_the_compiled_losses_are_not_compiled_again_after_their_first_update(setup):
    """``losses=True``: after the first update, later ones run the graphs already built, also after the process
    first checks a new type with tensordict's ``is_tensorclass`` (its memo dict was guarded on: both losses compiled
    again) and although the first traced rollout filled the imagination env's spec cache (guarded on being empty:
    the imagination loss compiled again at the second update). Dynamo with its ``eager`` backend: no kernels."""
    import torch._dynamo
    from tensordict import is_tensorclass

    env, batches = setup
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    parts, stepper = _agent(env)
    compile_networks(parts.loss, losses=True, backend="eager")
    graphs = []
    for i in range(3):
        sample = batches[i % 2].clone()
        sample.update(parts.sample_template(*sample.shape))
        stepper.step(None, sample)
        graphs.append(torch._dynamo.utils.counters["stats"]["unique_graphs"])
        is_tensorclass(type(f"NewType{i}", (), {}))  # a type tensordict has not seen
    assert graphs[0] >= 3 and graphs[1:] == [graphs[0]] * 2, graphs
    torch._dynamo.reset()


@pytest.mark.slow
def test_the_world_model_graph_under_inductor_gives_the_eager_rollout(setup):
    """The world model's slice as one inductor graph (``world_model=True``), with gradients on: the same beliefs,
    states and reconstructions as eager from the same random numbers. Before ``force_pointwise_cat`` in
    ``compile_workarounds``, the beliefs were off by up to 0.14 from the second step on (inductor's CPU ``cat``
    lowering); about 30 s of compilation."""
    import torch._dynamo
    import torch._inductor.config as inductor_config

    from mist_torchrl.training import compile_workarounds

    env, batches = setup
    compile_workarounds()
    torch._dynamo.reset()
    outs = []
    with inductor_config.patch(fallback_random=True):  # inductor draws eager's random numbers
        for compiled in (False, True):
            torch.manual_seed(0)
            parts = agents.agent(env, dreamer=agents.DEBUG_DREAMER)
            world_model = parts.loss.model_loss.world_model
            if compiled:
                world_model.compile(dynamic=False)
            sample = batches[0].clone()
            sample.update(parts.sample_template(*sample.shape))
            torch.manual_seed(5)
            outs.append(world_model(sample))
    eager, compiled = outs
    for key in ("belief", "state", "reco_observation"):
        torch.testing.assert_close(compiled["next", key], eager["next", key], rtol=1e-4, atol=1e-5, msg=key)
    assert compiled["next", "belief"].requires_grad
    torch._dynamo.reset()
