"""The structure networks of MIST-WM: the gated mask with its masked reward head and MINE
(:class:`MistStructure`), and the view of the mask the actor and the value read
(:class:`MaskedFeatures`). The objectives that train them are in
:mod:`mist_torchrl.structure.loss`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import DreamerV3MLP, SymExpTwoHot
from torchrl.objectives.utils import hold_out_net

from mist_torchrl import keys
from mist_torchrl.structure.dropin import check_masked_readers
from mist_torchrl.structure.mask import MASKED_BELIEF, MASKED_STATE, GatedMask, cover_mask
from mist_torchrl.structure.mine import MINE

__all__ = ["MaskedFeatures", "MaskedFeaturesModule", "MistStructure", "masked_features_module"]


class MistStructure(nn.Module):
    """The structure-learning networks: gated mask, masked reward head and MINE.

    Args (keyword-only):
        state_dim, belief_dim: sizes of DreamerV3's ``state`` (z) and ``belief`` (h).
        action_dim: action size (the masked reward head reads ``[m (.) s, a]``).
        task_dim: size of the task descriptor; MINE's ``g`` is ``[task, symlog reward]``. 0 (default):
            no descriptor, ``g`` is the reward alone (the paper's fallback).
        cover: which part of the latent the mask covers: ``"both"``, ``"belief"`` or ``"state"``.
        use_mask: ``False`` gives the "w/o mask" ablation: the gate is fixed open.
        hidden_dim, mlp_layers, num_reward_bins: masked reward head sizes.
        mine_hidden, mine_shuffles: MINE statistics-network width, marginal shuffles.
        temperature: straight-through width of the gate.
        gate: ``"paper"`` (``1(|s| + b_gate > 0)``) or ``"coordinate"`` (``1(b_gate > 0)``), see
            :class:`~mist_torchrl.structure.mask.GatedMask`.
        groups: block of each ``[state, belief]`` coordinate, for ``gate="block"``.
        masked_dynamics: add a residual one-step model in the masked space (``dynamics``), needed by
            :class:`MistStructureLoss` with ``sufficiency_horizon > 1``.
        reward_adversary: add a reward head on the coordinates the gate closes (``adversary_head``, sized as the
            masked reward head), needed by :class:`MistStructureLoss` with ``adversary_weight > 0``.
    """

    def __init__(
        self, *, state_dim: int, belief_dim: int, action_dim: int, task_dim: int = 0, cover: str = "both",
        use_mask: bool = True, hidden_dim: int = 64, mlp_layers: int = 1, num_reward_bins: int = 255,
        mine_hidden: int = 128, mine_shuffles: int = 1, temperature: float = 0.1, gate: str = "paper",
        masked_dynamics: bool = False, groups: torch.Tensor | None = None, reward_adversary: bool = False,
    ):
        super().__init__()
        dim = state_dim + belief_dim
        active = cover_mask(state_dim, belief_dim, cover)
        self.mask = GatedMask(dim, temperature=temperature, active=active if use_mask else torch.zeros(dim), gate=gate,
                              groups=groups)
        self.use_mask = use_mask
        self.state_dim, self.belief_dim, self.action_dim, self.task_dim = state_dim, belief_dim, action_dim, task_dim
        self.reward_head = DreamerV3MLP(dim + action_dim, num_reward_bins, depth=mlp_layers, num_cells=hidden_dim,
                                        outscale=0.0)
        self.two_hot = SymExpTwoHot(num_reward_bins)
        # With a task descriptor, g = [task, symlog reward]: a descriptor that is constant over the data
        # (one instruction per run) then still leaves MINE the reward to measure, instead of an MI of 0.
        self.mine = MINE(dim, task_dim + 1, hidden=mine_hidden, num_shuffles=mine_shuffles)
        # Multi-step sufficiency: a residual one-step model that lives in the masked space, so
        # rewards several steps ahead can only use what the mask lets through.
        self.dynamics = (DreamerV3MLP(dim + action_dim, dim, depth=mlp_layers, num_cells=hidden_dim, outscale=0.0)
                         if masked_dynamics else None)
        # The reward adversary (after TIA): it reads the closed coordinates alone, no action, so what it predicts
        # is what the latent outside the MIST states says about the reward.
        self.adversary_head = (DreamerV3MLP(dim, num_reward_bins, depth=mlp_layers, num_cells=hidden_dim, outscale=0.0)
                               if reward_adversary else None)

    def check_sizes(self, state: torch.Tensor, belief: torch.Tensor, action: torch.Tensor | None = None) -> None:
        """Raise a ``ValueError`` naming the sizes when the inputs do not match the ones the structure was built for."""
        got = {"state": state.shape[-1], "belief": belief.shape[-1]}
        want = {"state": self.state_dim, "belief": self.belief_dim}
        if action is not None:
            got["action"], want["action"] = action.shape[-1], self.action_dim
        if got != want:
            bad = ", ".join(f"{k} has {got[k]} (built for {k}_dim={want[k]})" for k in got if got[k] != want[k])
            raise ValueError(f"MistStructure: {bad}. With TorchRL's DreamerV3, state_dim = num_categoricals * "
                             f"num_classes and belief_dim = the RSSM's hidden size")

    def masked(self, state: torch.Tensor, belief: torch.Tensor, *, frozen: bool = False):
        """``(masked latent [.., D], gate [.., D])``; ``frozen``: no gradient reaches the mask's weights.

        Frozen calls on the very same ``state`` / ``belief`` tensors (unchanged since, same mask
        weights, same grad mode) return the previous result: two frozen readers of one latent mask
        it once.
        """
        if not frozen:
            return self.mask(torch.cat([state, belief], -1))
        if torch.compiler.is_compiling() or state.is_inference() or belief.is_inference():
            # Inference tensors have no version counter to check; inside torch.compile the check (is_inference,
            # _version) would break the graph, and the mask is a few ops of the graph.
            return self.mask.frozen(torch.cat([state, belief], -1))
        stamp = (state._version, belief._version, torch.is_grad_enabled(),
                 *(p._version for p in self.mask.parameters()))
        cached = self.__dict__.get("_frozen_cache")
        if cached is not None and cached[0] is state and cached[1] is belief and cached[2] == stamp:
            return cached[3]
        out = self.mask.frozen(torch.cat([state, belief], -1))
        self.__dict__["_frozen_cache"] = (state, belief, stamp, out)
        return out

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_frozen_cache", None)  # holds autograd graph tensors: never copied or pickled
        return state

    def step_masked(self, masked: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted next masked latent: ``x + dynamics([x, a])``."""
        if self.dynamics is None:
            raise RuntimeError("this MistStructure has no masked dynamics; build it with masked_dynamics=True")
        return masked + self.dynamics(torch.cat([masked, action.to(masked.dtype)], -1))

    def reward_logits(self, masked: torch.Tensor, action: torch.Tensor, *, frozen: bool = False) -> torch.Tensor:
        """Masked reward head logits; ``frozen``: no gradient reaches its weights (inputs still get one)."""
        inputs = torch.cat([masked, action.to(masked.dtype)], -1)
        if not frozen:
            return self.reward_head(inputs)
        with hold_out_net(self.reward_head):
            return self.reward_head(inputs)

    def adversary_logits(self, rest: torch.Tensor) -> torch.Tensor:
        """The reward adversary's two-hot logits from ``rest`` (the latent with its open coordinates zeroed)."""
        if self.adversary_head is None:
            raise RuntimeError("this MistStructure has no reward adversary; build it with reward_adversary=True")
        return self.adversary_head(rest)


class MaskedFeatures(nn.Module):
    """``(state, belief) -> (mist_state, mist_belief)`` with the mask's weights detached.

    Put it in front of the actor and value so that they read only the MIST states while
    RL gradients never reach the mask (the mask is applied through :meth:`GatedMask.frozen`).

    Args:
        structure: the :class:`MistStructure` whose mask is applied.
        register: hold the mask as a registered submodule (``mask``), so that ``state_dict()``,
            ``.to()``, ``TensorDict.from_module`` and every TorchRL weight sync of a module holding
            this one (the collection policy, a policy copied to a worker or another device) carry
            the mask's weights. ``False`` holds the structure by reference only: the value network
            uses that, so its slow target copy does not get a slow copy of the mask of its own.
    """

    def __init__(self, structure: MistStructure, *, register: bool = True):
        super().__init__()
        self.__dict__["structure"] = structure
        # Counted on the structure: its loss warns when nothing was ever built to read the masked latent.
        structure.__dict__["_masked_readers"] = structure.__dict__.get("_masked_readers", 0) + 1
        if register:
            self.mask = structure.mask

    def forward(self, state: torch.Tensor, belief: torch.Tensor, *, frozen: bool = True, gate: bool = False):
        """``(mist_state, mist_belief)``, plus the binary gate ``[.., D]`` with ``gate=True``; ``frozen=False``
        lets gradients reach the mask (a structure objective of your own)."""
        # A registered mask is the structure's own (a deepcopy copies both as one object, and weight
        # syncs write into it in place), so the structure's cached frozen path applies it.
        structure = self.structure
        if (state.shape[-1], belief.shape[-1]) != (structure.state_dim, structure.belief_dim) or \
                state.shape[:-1] != belief.shape[:-1]:
            raise ValueError(f"the mask was built for state_dim={structure.state_dim}, belief_dim={structure.belief_dim}; "
                             f"got state {tuple(state.shape)} and belief {tuple(belief.shape)} (same leading shape "
                             f"needed). With TorchRL's DreamerV3, state_dim = num_categoricals * num_classes and "
                             f"belief_dim = the RSSM's hidden size (rnn_hidden_dim)")
        masked, gates = structure.masked(state, belief, frozen=frozen)
        out = masked[..., : structure.state_dim], masked[..., structure.state_dim:]
        return (*out, gates) if gate else out


class MaskedFeaturesModule(TensorDictModuleBase):
    """The TensorDict module that applies a :class:`MistStructure`'s mask (the one way this package does):
    reads ``state`` / ``belief``, writes ``mist_state`` / ``mist_belief`` under the same prefix (pass
    ``state_key=("next", "state")`` etc. to mask the posterior of a world-model output), and the binary
    gate when ``gate_key`` is given.

    A direct read/write module rather than a ``TensorDictModule``: it runs at every imagination
    step, in front of the actor and the value, where ``TensorDictModule``'s generic output
    handling (``TensorDict.from_any`` per output) costs more than the mask itself.

    Keyword Args:
        register: see :class:`MaskedFeatures` (``True`` in an actor, ``False`` in a value network).
        frozen: ``True`` (default): no gradient reaches the mask (what the actor and value read);
            ``False``: the mask trains through it.
        state_key, belief_key: input keys. Defaults: ``"state"``, ``"belief"``.
        gate_key: also write the gate ``[.., state_dim + belief_dim]`` under this name (``None``: not written).
    """

    def __init__(self, structure: MistStructure, *, register: bool = True, frozen: bool = True,
                 state_key=keys.STATE, belief_key=keys.BELIEF, gate_key: str | None = None):
        super().__init__()
        self.module = MaskedFeatures(structure, register=register)
        self.frozen = frozen
        prefix = tuple(state_key[:-1]) if isinstance(state_key, tuple) else ()

        def key(name):
            return (*prefix, name) if prefix else name

        self.in_keys = [state_key, belief_key]
        self.out_keys = [key(MASKED_STATE), key(MASKED_BELIEF)] + ([key(gate_key)] if gate_key else [])
        self._readers_checked = False

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._readers_checked and not torch.compiler.is_compiling():
            self._readers_checked = True  # once: the sequence this module runs in reads mist_state, not state
            check_masked_readers(self)
        outputs = self.module(tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1]), frozen=self.frozen,
                              gate=len(self.out_keys) == 3)
        for key, value in zip(self.out_keys, outputs):
            tensordict.set(key, value)
        return tensordict


def masked_features_module(structure: MistStructure, *, register: bool = True, **kwargs) -> MaskedFeaturesModule:
    """Module writing ``mist_state`` / ``mist_belief`` from ``state`` / ``belief``, for a TorchRL sequence.

    Put it first in an actor (``register=True``: the mask's weights become part of the actor's, and
    of any policy holding it) or a value network (``register=False``, see :class:`MaskedFeatures`).
    ``kwargs``: the other options of :class:`MaskedFeaturesModule` (``frozen``, keys, ``gate_key``).
    """
    return MaskedFeaturesModule(structure, register=register, **kwargs)
