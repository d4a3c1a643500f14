"""Compiling the DreamerV3 learner with ``torch.compile``: the process-wide workarounds it needs, the learner's
parts compiled on their own (``compile_networks``, ``compile_regions``), and the env spec cache a traced graph reads."""

from __future__ import annotations

import functools

import torch

__all__ = ["REGIONAL_COMPILE", "compile_networks", "compile_regions", "compile_workarounds", "fill_spec_cache"]

#: ``compile_regions`` modes that compile parts of the learner and leave the step eager.
REGIONAL_COMPILE = ("networks", "world_model", "losses")


def compile_workarounds() -> None:
    """What ``torch.compile`` of the DreamerV3 learner step needs, set for the process (found on torch 2.13, kept
    on 2.14.1 without re-checking each one):

    - inductor's pattern matcher fails on the RSSM's slicing (``BackendCompilerFailed: Not all inputs to
      pattern found in match.kwargs ... slice_shape``): ``pattern_matcher = False``.
    - inductor's in-place buffer reuse (``inplace_buffers``) computes wrong world-model gradients. In the
      compiled backward, the encoder's and the posterior's MLP biases and norm weights come out as one
      buffer per pair (the two ``.grad`` tensors then share storage), and the posterior's other
      gradients are wrong too (relative error 1-2.5 against eager). The forward losses are right. Eager,
      ``aot_eager`` and ``aot_eager_decomp_partition`` give the eager gradients, and so does inductor with
      ``inplace_buffers = False``, so it is turned off (tests/test_recipe.py checks the compiled step
      against the eager one on the same batches).
    - inductor's CPU lowering of ``cat`` (``ConcatKernel``, each input computed straight into its slice of the
      output) computes a wrong RSSM rollout when the world model's slice is one graph with gradients on
      (``compile_networks(world_model=True)``): from the second step on the beliefs are off by about 0.1, with
      equal inputs, while ``aot_eager`` and inductor without gradients match eager. Inductor's compiler bisector
      points at one ``cat`` lowering; ``force_pointwise_cat = True`` (the lowering inductor uses off CPU) gives
      eager's values, so it is turned on.
    - tensordict's ``_is_tensorclass`` reads a module-level memo dict, so every graph that checks a type guards
      on the memo's length, and the first eager check of any new type later in the process throws those graphs
      away: the compiled actor and value losses were compiled twice each in a default run (a cold compile each
      time). Inside a graph the check reads the class attribute instead (``substitute_in_graph``; same answer,
      no memo), registered once per process."""
    import torch._inductor.config as inductor_config

    inductor_config.pattern_matcher = False
    inductor_config.inplace_buffers = False
    inductor_config.force_pointwise_cat = True
    _trace_tensorclass_check_without_memo()


@functools.cache  # once per process: dynamo refuses a second polyfill for one function
def _trace_tensorclass_check_without_memo() -> None:
    """What ``compile_workarounds`` registers for tensordict's ``_is_tensorclass`` (see there)."""
    from tensordict import utils as td_utils

    @torch.compiler.substitute_in_graph(td_utils._is_tensorclass)
    def _is_tensorclass(cls: type) -> bool:
        return getattr(cls, "_is_tensorclass", False)


def compile_networks(loss: torch.nn.Module, *, world_model: bool = False, losses: bool = False,
                     **compile_kwargs) -> list[str]:
    """Regional compilation of a DreamerV3 learner: each network of ``loss``, with the tensordict keys it reads
    and writes, through ``torch.compile`` in place (``nn.Module.compile``); the losses' own code and TorchRL's
    imagination rollout (unless ``losses=True``), the top-level loss and the optimizer stay eager, so the stepper's
    non-finite-loss check still runs. Returns the modules compiled, as attribute paths from ``loss``. Calls
    :func:`compile_workarounds` first.

    Compiled, each as its own graph: every ``TensorDictModule`` and
    :class:`~mist_torchrl.world_model.dreamer.KeyedModule` (one network and its keys; also in the networks
    a loss keeps out of its submodules, such as the value model it calls with swapped-in parameters),
    :class:`~mist_torchrl.world_model.dreamer.FirstObservationPosterior`, the world model of each
    model-based env in ``loss`` (the imagination's ``WorldModelWrapper``: one imagined step) and every
    ``DreamerV3MLP`` a loss calls directly (the structure's reward head). A module inside one already
    compiled is part of that graph. ``world_model=True`` compiles each ``DreamerV3ModelLoss``'s world model
    (the encoder, the RSSM rollout over the whole slice, the heads) as one graph instead of its parts: a
    longer compile for a faster update (RESULTS.md, "Compiled networks"). ``losses=True`` does what
    ``world_model=True`` does and also compiles the imagination loss (``DreamerV3ActorLoss``: TorchRL's rollout
    through the imagination env, the lambda returns) and the value loss (``DreamerV3ValueLoss``) as one graph
    each: the longest compile and the fastest update. The networks those losses call stay compiled on their own
    as well, for the calls from outside the two graphs (the collection policy, the replay-value term); inside a
    compiled loss they are traced into its graph.

    The modules stay shared: where the collection policy calls one of them (the actor's network), it runs
    compiled there too, and each new input shape or grad mode compiles it once more. The weights, their
    names and the state dict are unchanged. ``compile_kwargs`` go to ``torch.compile`` (default
    ``dynamic=False``: the learner's shapes are fixed). Dynamo's per-function recompile limit is raised to
    64 for the process (each compiled instance and shape is one entry of its class's ``forward``).

    Examples:
        >>> from mist_torchrl.envs import FactoredPOMDPEnv
        >>> from mist_torchrl.world_model import make_dreamer_v3
        >>> env = FactoredPOMDPEnv("default", num_envs=2)
        >>> parts = make_dreamer_v3(obs_key="observation", obs_shape=(32,),
        ...                         action_spec=env.action_spec, hidden_dim=16, rnn_hidden_dim=16,
        ...                         num_categoricals=4, num_classes=4, obs_embed_dim=16)
        >>> compile_networks(parts.loss)[:2]
        ['model_loss.world_model.module.0', 'model_loss.world_model.module.1']
    """
    import torch._dynamo
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.envs.model_based import ModelBasedEnvBase
    from torchrl.modules.models.model_based import DreamerV3MLP
    from torchrl.objectives import DreamerV3ActorLoss, DreamerV3ModelLoss, DreamerV3ValueLoss

    from mist_torchrl.world_model.dreamer import FirstObservationPosterior, KeyedModule

    compile_workarounds()
    # Dynamo keeps its compiled graphs per function: every KeyedModule instance, input shape and grad mode is one
    # entry of KeyedModule.forward, and past the default limit (8) a call runs eager with a warning.
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    compile_kwargs.setdefault("dynamic", False)
    graphs = {id(m.world_model) for m in loss.modules() if isinstance(m, ModelBasedEnvBase)}
    if world_model or losses:
        graphs |= {id(m.world_model) for m in loss.modules() if isinstance(m, DreamerV3ModelLoss)}
    # TorchRL's losses keep the networks they call with swapped-in parameters (the value model) outside their
    # submodules, in their __dict__: those are walked too.
    trees, seen = [("", loss)], {id(m) for m in loss.modules()}
    for prefix, owner in loss.named_modules():
        for attr, value in vars(owner).items():
            if isinstance(value, torch.nn.Module) and id(value) not in seen:
                trees.append((f"{prefix}.{attr}" if prefix else attr, value))
                seen |= {id(m) for m in value.modules()}
    kinds = (TensorDictModule, KeyedModule, FirstObservationPosterior, DreamerV3MLP)
    compiled, covered = [], set()  # names compiled; ids of the modules compiled and of those inside them
    for prefix, tree in trees:
        for name, module in tree.named_modules(prefix=prefix):
            if id(module) in covered:
                continue  # compiled already, or traced into its parent's graph
            one_network = isinstance(module, kinds) and not isinstance(module, TensorDictSequential)
            if id(module) in graphs or one_network:
                module.compile(**compile_kwargs)
                compiled.append(name)
                covered |= {id(m) for m in module.modules()}
    if losses:
        for module in loss.modules():
            if isinstance(module, ModelBasedEnvBase):
                fill_spec_cache(module)
        for name, module in loss.named_modules():
            if isinstance(module, (DreamerV3ActorLoss, DreamerV3ValueLoss)):
                module.compile(**compile_kwargs)
                compiled.append(name)
    return compiled


def fill_spec_cache(env) -> list[str]:
    """Compute every spec-derived value a TorchRL env caches (``done_keys``, ``reward_keys``, ``_step_mdp``, ...:
    the attributes TorchRL decorates with its ``_cache_value``) now, eagerly, and return their names.

    A graph that traces through an env whose cache is still empty guards on the cache being empty and fills it as a
    side effect, so its second call fails that guard and compiles the graph again: ``compile_networks(losses=True)``
    would compile the imagination loss twice. With the cache full before the first trace, the guard holds."""
    from torchrl.envs.common import _cache_value

    if not env.is_spec_locked:
        return []  # TorchRL caches only with locked specs
    cached = _cache_value(lambda self: None).__code__  # the wrapper's code object, shared by every cached attribute
    names = []
    for klass in type(env).__mro__:
        for name, attr in vars(klass).items():
            fn = attr.fget if isinstance(attr, property) else attr
            if getattr(fn, "__code__", None) is not cached or name in names:
                continue
            if isinstance(attr, property):
                getattr(env, name)
            else:
                fn(env)
            names.append(name)
    return names


def compile_regions(mode, loss) -> list[str]:
    """Compile ``loss`` in place as ``mode`` asks, for ``mode`` in :data:`REGIONAL_COMPILE` (:func:`compile_networks`:
    ``networks`` the networks, ``world_model`` also the world model of each imagination step, ``losses`` also the
    loss modules); any other value (``False``, ``True``: the stepper's ``compile_train_step``) compiles nothing
    here. Returns the names of the modules compiled."""
    if mode not in REGIONAL_COMPILE:
        return []
    return compile_networks(loss, world_model=mode == "world_model", losses=mode == "losses")
