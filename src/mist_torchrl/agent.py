"""A DreamerV3 / MIST-WM agent from a plain description, and back from a checkpoint.

The description (an *agent spec*) is a dict of plain values and tensors, so a checkpoint can hold
it and anything (another recipe, a notebook, :class:`~mist_torchrl.policies.mist_state.MistStateTransform`)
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

from mist_torchrl import keys
from mist_torchrl.training.checkpoint import load_checkpoint, resolve_checkpoint
from mist_torchrl.world_model import DreamerV3Parts, make_dreamer_v3

__all__ = ["agent_spec", "load_agent", "make_agent"]

_SPEC_KEYS = ("dreamer", "action_low", "action_high", "structure", "structure_loss")


def agent_spec(env, *, dreamer: dict, structure: dict | None = None, structure_loss: dict | None = None) -> dict:
    """The agent spec of a (MIST-)DreamerV3 agent on ``env``: what a caller chooses, plus what the env fixes.

    ``dreamer``: :func:`~mist_torchrl.world_model.make_dreamer_v3` keyword arguments (sizes, imagination, value);
    ``obs_key`` / ``obs_shape`` come from ``env`` (``env.suite_info.obs_key``). ``structure``: ``None`` for plain
    DreamerV3, else :class:`~mist_torchrl.structure.MistStructure` keyword arguments beyond what the world model
    fixes (``state_dim``, ``belief_dim``, ``action_dim``, ``hidden_dim``, the latent blocks for ``gate="block"``,
    and ``task_dim`` from the env's ``"task"`` key when ``structure_loss`` has ``use_task=True``), e.g. ``{}``
    for the defaults. ``structure_loss``: :class:`~mist_torchrl.structure.MistStructureLoss` keyword arguments.

    Example:
        >>> from mist_torchrl.envs import EnvFactory
        >>> env = EnvFactory(suite="factored", task="default")(num_envs=1, seed=0)
        >>> parts = make_agent(agent_spec(env, dreamer={"hidden_dim": 64}, structure={}))
    """
    obs_key = env.suite_info.obs_key
    action_dim = int(env.action_spec.shape[-1])
    low, high = (b.reshape(-1, action_dim)[0].clone().cpu() for b in (env.action_spec.space.low,
                                                                      env.action_spec.space.high))
    dreamer = {"obs_key": obs_key, "obs_shape": list(env.observation_spec[obs_key].shape[1:]), **dreamer}
    if structure is not None:
        import inspect

        from mist_torchrl.world_model import latent_blocks

        defaults = {k: p.default for k, p in inspect.signature(make_dreamer_v3).parameters.items()}
        size = {k: dreamer.get(k, defaults[k]) for k in ("num_categoricals", "num_classes", "rnn_hidden_dim",
                                                         "hidden_dim", "num_blocks")}
        # A denoised latent's structure covers what the actor reads: x (one part of the stock sizes), or [x, y].
        read = (len((dreamer.get("denoised") or {}).get("actor_input", "x"))
                if dreamer.get("latent", "stock") == "denoised" else 1)
        state_dim = read * size["num_categoricals"] * size["num_classes"]
        use_task = bool((structure_loss or {}).get("use_task", False))
        fixed = {"state_dim": state_dim, "belief_dim": read * size["rnn_hidden_dim"], "action_dim": action_dim,
                 "hidden_dim": size["hidden_dim"],
                 "task_dim": int(env.observation_spec[keys.TASK].shape[-1]) if use_task else 0}
        if structure.get("gate") == "block":
            fixed["groups"] = latent_blocks(state_dim=state_dim, belief_dim=size["rnn_hidden_dim"],
                                            num_blocks=size["num_blocks"])
        structure = {**fixed, **structure}
    return {"dreamer": dreamer, "action_low": low, "action_high": high, "structure": structure,
            "structure_loss": dict(structure_loss or {}) if structure is not None else None}


#: Arguments of the research switches removed after 8ceaf9d, with the value each had on the paper's path (``None``: any
#: value, it mattered only with another switch on). A spec from before holds them; on the paper's path they are dropped.
_REMOVED = {
    "dreamer": {"imagination_reward": "world_model", "task_blocks": 0, "decoder_task_grad": None,
                "task_kl_weight": None, "world_model_heads": None},
    "structure": {"projected": False, "projection_init": None, "units": False, "units_horizon": None, "closed": None},
    "structure_loss": {"projection_decay": None, "rate_weight": 0.0, "units_weight": None},
}


def _without_removed_switches(spec: dict) -> dict:
    """``spec`` without the removed research switches' arguments; a ``ValueError`` naming the switch when the spec's
    agent used one (its code is at commit 8ceaf9d)."""
    spec = dict(spec)
    for part, removed in _REMOVED.items():
        if not spec.get(part):
            continue
        kept = dict(spec[part])
        for name, paper_value in removed.items():
            if name not in kept:
                continue
            value = kept.pop(name)
            on_paper_path = paper_value is None or value == paper_value or (name == "units" and value is None)
            if part == "structure" and name == "closed" and value is not None:
                on_paper_path = not bool(torch.as_tensor(value).any())
            if not on_paper_path:
                raise ValueError(f"this agent was trained with the research switch {name}={value!r}, removed after "
                                 "commit 8ceaf9d (RESULTS.md, 'Removed research switches'); load it with that commit")
        spec[part] = kept
    return spec


def make_agent(spec: dict, *, device: torch.device | str = "cpu") -> DreamerV3Parts:
    """Build the agent ``spec`` describes (see the module docstring); ``parts.spec`` is ``spec``. A spec written before
    the research switches were removed loads when its agent was on the paper's path."""
    missing = [k for k in _SPEC_KEYS if k not in spec]
    if missing:
        raise ValueError(f"agent spec lacks {missing}; it needs {list(_SPEC_KEYS)}")
    spec = _without_removed_switches(spec)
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
    # The mask's all-open "closed" buffer of the removed split latent (make_agent refused any other value).
    parts.loss.load_state_dict({k: v for k, v in state["loss"].items() if not k.endswith("mask.closed")})
    return parts, state
