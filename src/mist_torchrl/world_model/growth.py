"""The expandable latent (paper Appendix "Expandable Latent Space"): grow a trained agent's stochastic state.

Moving from task ``T_i`` to ``T_{i+1}``, :func:`grow_latent` widens the latent ``z`` (the ``state``) of an agent
built by :func:`~mist_torchrl.agent.make_agent` by ``grow`` coordinates, so that at the moment of growth, before any
update, the grown agent computes what the old one computed, and the new coordinates are trainable:

* **Producers** of the latent (the last linear layers of TorchRL's ``RSSMPosteriorV3`` and ``RSSMPriorV3``, which
  output the categorical logits): old rows copied, new rows as a fresh agent initialises them.
* **Consumers** of the latent (every linear layer whose input holds ``state``: the block GRU's
  ``state_projection`` in ``RSSMPriorV3``, the decoder, reward and continuation heads, the actor and the value and
  its slow target copy, and, with MIST-WM, the masked reward head, MINE's statistics network and the masked
  dynamics): old columns copied, the new columns zero. The new coordinates therefore change no output, and since
  the new columns' gradient is ``d loss / d output (x) new input``, they train from the first update; once they are
  nonzero the gradient reaches the producers' new rows through the heads too (from the start it reaches them
  through the KL terms of the world-model loss).
* **The mask** (``GatedMask`` of ``MistStructure``): old ``b_gate`` / ``r_mag`` / ``b_mag`` / ``active`` entries
  copied, the new coordinates' entries as a fresh mask has them (open, ``active`` per ``cover``).
* **Everything else** (encoder, the RSSM below the latent layers, norms, bins, return normalisation, MINE's moving
  average, the structure schedule's ``progress``) is copied as is.

Everywhere the latent enters a concatenation it comes first (``[state, belief]``, ``[state, belief, action]``,
``[state, belief, task, reward]``, ``[state, action]``), so along every grown dimension the new entries sit at
positions ``[state_dim, state_dim + grow)`` and the old entries keep their order around them.
"""

from __future__ import annotations

import inspect
from typing import NamedTuple

import torch

from mist_torchrl.world_model.dreamer import DreamerV3Parts, make_dreamer_v3

__all__ = ["Growth", "earlier_mask_state", "grow_latent", "grown_spec"]


class Growth(NamedTuple):
    """What :func:`grow_latent` returns: the grown agent, its agent spec (``parts.spec``), and the optimizer over its
    parameters with the old state carried (``None`` when no optimizer was given)."""

    parts: DreamerV3Parts
    spec: dict
    optimizer: torch.optim.Optimizer | None


def _dreamer_sizes(dreamer: dict) -> dict:
    defaults = {k: p.default for k, p in inspect.signature(make_dreamer_v3).parameters.items()}
    return {k: dreamer.get(k, defaults[k]) for k in ("num_categoricals", "num_classes", "independent_blocks",
                                                     "obs_shape")}


def _check_grow(grow, num_classes: int) -> int:
    if isinstance(grow, bool) or not isinstance(grow, int) or grow < 1:
        raise ValueError(f"grow must be a positive integer (latent coordinates to add), got grow={grow!r}")
    if grow % num_classes:
        raise ValueError(f"grow={grow} is not a multiple of num_classes={num_classes}: the categorical latent grows by "
                         f"whole categoricals (grow // num_classes new ones of num_classes classes each)")
    return grow


def grown_spec(spec: dict, *, grow: int) -> dict:
    """The agent spec (:mod:`mist_torchrl.agent`) of ``spec``'s agent with its stochastic state grown by ``grow``
    coordinates: ``dreamer["num_categoricals"]`` grows by ``grow // num_classes`` and, with MIST-WM,
    ``structure["state_dim"]`` by ``grow``; nothing else changes. ``spec`` is not modified.

    Raises ``ValueError`` (naming the value) when ``grow`` is not a positive multiple of ``num_classes``, and for the
    latents growth cannot keep the function of: pixel observations (TorchRL's ``DreamerV3ImageDecoder`` reads the
    latent through a block-diagonal projection whose blocks are contiguous slices of ``[state, belief]``, which
    move when the state grows), ``independent_blocks=True`` and ``gate="block"`` (the categoricals' assignment to
    blocks is by contiguous groups, which moves too).
    """
    dreamer = dict(spec["dreamer"])
    sizes = _dreamer_sizes(dreamer)
    grow = _check_grow(grow, int(sizes["num_classes"]))
    if len(sizes["obs_shape"]) == 3:
        raise ValueError(f"grow_latent does not grow agents on pixels (obs_shape={tuple(sizes['obs_shape'])}): "
                         "TorchRL's DreamerV3ImageDecoder reads [state, belief] through a block-diagonal projection "
                         "whose blocks are contiguous slices of it, which a wider state moves")
    if sizes["independent_blocks"]:
        raise ValueError("grow_latent does not grow independent_blocks=True latents: the categoricals are assigned to "
                         "blocks by contiguous groups, which more categoricals would reassign")
    if dreamer.get("latent", "stock") != "stock":
        raise ValueError(f"grow_latent grows the stock latent only, not latent={dreamer['latent']!r}: a denoised "
                         "latent's parts lie side by side in state / belief, which one wider state would shift")
    structure = spec.get("structure")
    if structure is not None and structure.get("gate") == "block":
        raise ValueError("grow_latent does not grow a gate='block' mask: its groups follow the independent blocks")
    dreamer["num_categoricals"] = int(sizes["num_categoricals"]) + grow // int(sizes["num_classes"])
    out = {**spec, "dreamer": dreamer}
    if structure is not None:
        out["structure"] = {**structure, "state_dim": int(structure["state_dim"]) + grow}
    return out


#: ``b_gate`` of a coordinate :func:`earlier_mask_state` closes: ``|s| + b_gate`` stays below 0 for any latent value
#: below 1e6 in magnitude (a one-hot state, a belief of tanh-bounded GRU units).
CLOSED_GATE = -1e6


def earlier_mask_state(mask_state: dict, *, state_dim: int, new_state_dim: int) -> dict:
    """An earlier task's mask (a ``GatedMask`` state dict over ``[state, belief]``, ``state_dim`` state coordinates)
    on the latent it has grown into (``new_state_dim``): that task's selection, with nothing added.

    The old coordinates keep their entries (``b_gate``, ``r_mag``, ``b_mag``, ``active``); the state coordinates
    added since, at ``[state_dim, new_state_dim)`` as :func:`grow_latent` places them, are covered and closed
    (``b_gate`` :data:`CLOSED_GATE`: gate 0 under either gate rule, ``1(|s| + b_gate > 0)`` or ``1(b_gate > 0)``),
    since that task never chose them. Load it into the grown agent's ``structure.mask`` to read what the earlier
    task's MIST states hold on the later latent (:func:`~mist_torchrl.evaluation.structure_report`)."""
    grow = new_state_dim - state_dim
    if grow < 0:
        raise ValueError(f"new_state_dim={new_state_dim} is smaller than the mask's state_dim={state_dim}")
    fill = {"b_gate": CLOSED_GATE, "r_mag": 0.0, "b_mag": 0.0, "active": True}
    if set(mask_state) != set(fill):
        raise ValueError(f"not a coordinate mask's state (entries {sorted(mask_state)}; expected {sorted(fill)}): "
                         "a gate='block' mask has no per-coordinate selection to carry")
    out = {}
    for key, value in mask_state.items():
        new = torch.full((grow,), fill[key], dtype=value.dtype, device=value.device)
        out[key] = torch.cat([value[:state_dim], new, value[state_dim:]])
    return out


def _positions(old: int, new: int, *, at: int, grow: int, name: str) -> torch.Tensor:
    """Where the ``old`` entries of a dimension go in the grown one: around ``[at, at + grow)``."""
    if new - old != grow or old < at:
        raise RuntimeError(f"cannot grow {name}: a dimension goes from {old} to {new}, not by grow={grow} around the "
                           f"state's {at} coordinates; this module reads the latent in a way growth does not know")
    return torch.cat([torch.arange(at), torch.arange(at + grow, new)])


def _widen(old: torch.Tensor, fresh: torch.Tensor, *, at: int, grow: int, name: str,
           zero_new_columns: bool) -> torch.Tensor:
    """``old`` placed into a copy of ``fresh`` (the grown tensor as initialised) along every dimension that grew; with
    ``zero_new_columns``, the new columns of a 2-D weight (an ``nn.Linear`` reading the latent) are zero."""
    if old.shape == fresh.shape:
        return old.detach().clone()
    if old.dim() != fresh.dim() or old.dim() > 2:
        raise RuntimeError(f"cannot grow {name} from {tuple(old.shape)} to {tuple(fresh.shape)}: only vectors and "
                           "linear weights read or write the latent in the agents growth knows")
    out = fresh.detach().clone()
    if zero_new_columns and out.dim() == 2 and old.shape[1] != out.shape[1]:
        out[:, at:at + grow] = 0
    index = []
    for d, (o, n) in enumerate(zip(old.shape, out.shape)):
        pos = torch.arange(n) if o == n else _positions(o, n, at=at, grow=grow, name=name)
        index.append(pos.to(out.device).view([-1 if i == d else 1 for i in range(out.dim())]))
    out[tuple(index)] = old.detach().to(out.dtype)
    return out


def _widen_state_dict(old: dict, fresh: dict, *, at: int, grow: int, prefix: str) -> dict:
    if old.keys() != fresh.keys():
        missing, extra = sorted(set(fresh) - set(old)), sorted(set(old) - set(fresh))
        raise RuntimeError(f"the grown {prefix} holds other entries than the old one (new: {missing}, gone: {extra})")
    return {k: _widen(old[k], fresh[k], at=at, grow=grow, name=f"{prefix}.{k}", zero_new_columns=True) for k in old}


def _grown_optimizer(optimizer: torch.optim.Optimizer, old: DreamerV3Parts, new: DreamerV3Parts, *, at: int,
                     grow: int) -> torch.optim.Optimizer:
    """An optimizer of ``optimizer``'s class and groups over ``new``'s parameters, with ``optimizer``'s state: each
    state tensor shaped like its parameter is widened like it (zeros at the new entries), the rest copied."""
    name_of = {id(p): n for n, p in old.loss.named_parameters()}
    new_params = dict(new.loss.named_parameters())
    mapped = {}
    for group in optimizer.param_groups:
        for p in group["params"]:
            name = name_of.get(id(p))
            mapped[id(p)] = p if name is None else new_params[name]  # parameters outside the agent stay as they are
    cls = type(optimizer)
    accepted = {n for n, prm in inspect.signature(cls.__init__).parameters.items()
                if prm.kind in (prm.KEYWORD_ONLY, prm.POSITIONAL_OR_KEYWORD)} - {"self", "params", "parameters"}
    groups = [{**{k: v for k, v in g.items() if k != "params"}, "params": [mapped[id(p)] for p in g["params"]]}
              for g in optimizer.param_groups]
    grown = cls(groups, **{k: v for k, v in optimizer.defaults.items() if k in accepted})
    state = optimizer.state_dict()
    olds = [p for g in optimizer.param_groups for p in g["params"]]
    news = [p for g in grown.param_groups for p in g["params"]]
    carried = {}
    for index, entry in state["state"].items():
        p_old, p_new = olds[index], news[index]
        carried[index] = {
            k: _widen(v, torch.zeros(p_new.shape, dtype=v.dtype, device=v.device), at=at, grow=grow,
                      name=f"optimizer state {k!r} of {name_of.get(id(p_old), index)}", zero_new_columns=False)
            if torch.is_tensor(v) and v.shape == p_old.shape and p_old.shape != p_new.shape else v
            for k, v in entry.items()}
    grown.load_state_dict({"state": carried, "param_groups": state["param_groups"]})
    return grown


def grow_latent(parts: DreamerV3Parts, *, grow: int, optimizer: torch.optim.Optimizer | None = None,
                seed: int | None = None) -> Growth:
    """``parts`` with its stochastic state grown by ``grow`` coordinates, function-preserving (module docstring).

    The latent is DreamerV3's categorical ``z`` of ``num_categoricals x num_classes``; it grows by whole
    categoricals: ``grow // num_classes`` new ones, so ``grow`` must be a multiple of ``num_classes`` (the paper's
    32 with the recipe's 8 classes: 4 new categoricals). The belief ``h`` keeps its size. The grown agent is
    :func:`~mist_torchrl.agent.make_agent` of :func:`grown_spec` (so a checkpoint of it rebuilds with
    ``load_agent``), on ``parts``' device, with every tensor of the old agent copied into it as the module
    docstring says; ``parts`` itself is left untouched.

    Args:
        parts: an agent built by :func:`~mist_torchrl.agent.make_agent` (``parts.spec`` set), plain DreamerV3 or
            MIST-WM, on vector observations.

    Keyword Args:
        grow: coordinates to add (the paper's ``Delta d``).
        optimizer: the optimizer over ``parts``' parameters (e.g. the recipe's ``make_dreamer_optimizer``, or any
            ``torch.optim.Optimizer`` whose constructor takes its ``defaults`` as keywords). A new one of the same
            class and param groups (same hyperparameters and step counters) over the grown parameters is returned,
            with the state of every parameter carried: for a widened parameter its moments (``rms`` / ``momentum``
            of DreamerV3's optimizer, ``exp_avg`` / ``exp_avg_sq`` of Adam) keep their old entries and are zero at
            the new ones. Parameters of the optimizer that are not the agent's are kept as they are (a module outside
            the agent that reads the latent is not grown here). LR schedulers of the old optimizer are not carried.
        seed: seeds the fresh initialisation of the new rows (under a forked RNG: the global RNG is untouched);
            ``None`` draws it from the global RNG, as ``make_agent`` does.

    Returns:
        :class:`Growth` ``(parts, spec, optimizer)``.

    Not carried: Python-level state of the losses (the structure loss's ``set_progress`` flag: call
    ``set_progress`` on the grown loss as before; its ``progress`` buffer is copied). The caller rebuilds what is
    sized by the latent outside the agent: the envs' recurrent primer (``add_recurrent_primer`` with the new
    ``parts.state_dim``) and anything holding the old ``state`` tensors.

    Raises:
        ValueError: ``grow`` not a positive multiple of ``num_classes`` (naming both), or a latent growth cannot
            keep the function of (:func:`grown_spec`), or ``parts`` not built by ``make_agent``.
    """
    from mist_torchrl.agent import make_agent

    if parts.spec is None:
        raise ValueError("grow_latent needs an agent built by mist_torchrl.agent.make_agent (parts.spec is None)")
    spec = grown_spec(parts.spec, grow=grow)
    at = parts.state_dim
    if parts.structure is not None and parts.structure.state_dim != at:
        raise ValueError(f"parts.state_dim={at} but its structure has state_dim={parts.structure.state_dim}")
    device = next(parts.loss.parameters()).device
    if seed is None:
        new = make_agent(spec, device=device)
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            new = make_agent(spec, device=device)
    if new.state_dim != at + grow:
        raise RuntimeError(f"the grown spec built state_dim={new.state_dim}, expected {at} + {grow}")
    with torch.no_grad():
        # The loss holds every network (world model, actor, value and its target, structure); the policy and the
        # value are loaded too in case they hold tensors of their own (shared ones are written twice, the same).
        for name in ("loss", "policy", "value"):
            module_old, module_new = getattr(parts, name), getattr(new, name)
            module_new.load_state_dict(_widen_state_dict(module_old.state_dict(), module_new.state_dict(), at=at,
                                                         grow=grow, prefix=name))
    grown_opt = None if optimizer is None else _grown_optimizer(optimizer, parts, new, at=at, grow=grow)
    return Growth(new, new.spec, grown_opt)
