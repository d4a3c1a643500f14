"""``collector.compile_policy=true``: the collection policy through ``torch.compile`` (TorchRL's ``compile_policy``).

The policy must compile as one graph (with the two graph breaks it once had, a DMC call took 1.68 ms against 0.88 ms
in one graph, after a compile four times as long), act as the eager policy does, and read the current weights: the
mask's frozen coefficients are cached in eager, and a compiled graph must not keep a stale copy of them.
"""

import agents
import pytest
import torch
from test_scale import _mask_reaches_workers
from torchrl.envs.utils import ExplorationType, set_exploration_type


def _policy_and_input(*, mist):
    """The recipe's collection policy on preset=debug (``mist``: mist.enabled) and a reset of its 4 training envs."""
    factory = agents.env_factory()
    probe = factory(num_envs=1, seed=0)
    parts = agents.agent(probe, dreamer=agents.DEBUG_DREAMER, mist=mist)
    probe.close()
    env = factory(num_envs=4, seed=0, state_dim=parts.state_dim, belief_dim=parts.belief_dim)
    td = env.reset()
    env.close()
    return parts, td


@pytest.mark.parametrize("mist", [True, False], ids=["mist", "plain"])
def test_collection_policy_compiles_as_one_graph_and_acts_as_eager(mist):
    parts, td = _policy_and_input(mist=mist)
    policy = parts.policy
    torch._dynamo.reset()
    compiled = torch.compile(policy, fullgraph=True)  # raises on any graph break
    with torch._inductor.config.patch(fallback_random=True), torch.no_grad(), \
            set_exploration_type(ExplorationType.RANDOM):
        for step in range(3):  # the belief moves, the weights too: the same graph, the same values
            torch.manual_seed(step)
            eager_out = policy(td.clone())
            torch.manual_seed(step)
            compiled_out = compiled(td.clone())
            for key in ("action", "state", ("next", "belief")):
                torch.testing.assert_close(compiled_out[key], eager_out[key], rtol=1e-4, atol=1e-5)
            if "mist_state" in eager_out.keys():
                torch.testing.assert_close(compiled_out["mist_state"], eager_out["mist_state"], rtol=1e-4, atol=1e-5)
            td.set("belief", eager_out["next", "belief"])
            with torch.no_grad():
                for p in policy.parameters():
                    p.add_(0.01 * torch.randn_like(p))


def test_compiled_collection_policy_sees_a_mask_update():
    # One Collector in this process with compile_policy: closing every gate on the learner's mask must close them
    # in the compiled policy from the next batch on (no coefficients frozen into the graph).
    _mask_reaches_workers(compile_policy=True)


@pytest.mark.slow  # 20-30 s each on 2 cores: every worker compiles its own policy
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_compiled_worker_policies_see_a_mask_update(backend):
    if backend == "ray":
        pytest.importorskip("ray", reason='needs the scale extra: pip install -e ".[scale]"')
    _mask_reaches_workers(workers=2, backend=backend, compile_policy=True)
