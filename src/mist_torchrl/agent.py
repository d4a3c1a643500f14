"""A DreamerV3 / MIST-WM agent from a plain description, and back from a checkpoint.

The description (an *agent spec*) is a dict of plain values and tensors, so a checkpoint can hold
it and anything (another recipe, a notebook, :class:`~mist_torchrl.mist_state.MistStateTransform`)
can rebuild the very networks a run trained, without the run's config:

- ``"dreamer"``: keyword arguments of :func:`~mist_torchrl.world_model.make_dreamer_v3` (not
  ``action_spec``, ``structure_loss`` or ``device``);
- ``"action_low"`` / ``"action_high"``: ``[action_dim]`` bounds of the action;
- ``"structure"`` / ``"structure_loss"``: keyword arguments of
  :class:`~mist_torchrl.structure.MistStructure` and of
  :class:`~mist_torchrl.structure.MistStructureLoss` (its first argument aside), or ``None`` for plain
  DreamerV3.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torchrl.data import Bounded

from mist_torchrl.checkpoint import load_checkpoint, resolve_checkpoint
from mist_torchrl.world_model import DreamerV3Parts, make_dreamer_v3

__all__ = ["load_agent", "make_agent"]

_SPEC_KEYS = ("dreamer", "action_low", "action_high", "structure", "structure_loss")


def make_agent(spec: dict, *, device: torch.device | str = "cpu") -> DreamerV3Parts:
    """Build the agent ``spec`` describes (see the module docstring); ``parts.spec`` is ``spec``."""
    missing = [k for k in _SPEC_KEYS if k not in spec]
    if missing:
        raise ValueError(f"agent spec lacks {missing}; it needs {list(_SPEC_KEYS)}")
    structure_loss = None
    if spec["structure"] is not None:
        from mist_torchrl.structure import MistStructure, MistStructureLoss

        structure_loss = MistStructureLoss(MistStructure(**spec["structure"]), **(spec["structure_loss"] or {}))
    low, high = torch.as_tensor(spec["action_low"]), torch.as_tensor(spec["action_high"])
    dreamer = dict(spec["dreamer"])
    dreamer["obs_shape"] = tuple(dreamer["obs_shape"])
    parts = make_dreamer_v3(**dreamer, action_spec=Bounded(low, high, low.shape), structure_loss=structure_loss,
                            device=device)
    parts.spec = spec
    return parts


def load_agent(path: str | Path, *, device: torch.device | str = "cpu") -> tuple[DreamerV3Parts, dict]:
    """``(parts, state)``: the agent of a ``mist_dreamer.py`` checkpoint with its trained weights, and the
    checkpoint's state dict (``state["config"]`` is the run's resolved config).

    ``path`` is a checkpoint folder or a checkpoints folder (its ``latest``). The replay buffer is not read.
    """
    path = resolve_checkpoint(path)
    state = load_checkpoint(path)
    if "agent" not in state:
        raise ValueError(f"checkpoint {path} has no agent spec (it was written before checkpoints carried one); "
                         "train a new one with python recipes/mist_dreamer.py checkpoint.every=<steps>")
    parts = make_agent(state["agent"], device=device)
    parts.loss.load_state_dict(state["loss"])
    return parts, state
