"""A latent priced by part, after Denoised MDP (Wang et al. 2022): ``latent="denoised"`` of
:func:`~mist_torchrl.world_model.make_dreamer_v3`.

The paper's path (``latent="stock"``) has one RSSM whose every coordinate may mix every factor of the world,
so a per-coordinate mask cannot remove a distractor that all coordinates carry. Here the latent is three parts,
each with its own TorchRL ``RSSMPriorV3`` (its own recurrent cell) and ``RSSMPosteriorV3``:

- ``x``: the prior reads ``x`` and the action (controllable; the reward's ``r_x``, the only reward in imagination);
- ``y``: the prior reads ``y`` alone, no action (uncontrollable; the reward's ``r_y``);
- ``z``: the prior reads ``x``, ``y``, ``z`` and the action (the rest: only the decoder reads it);
- each part's posterior reads its own belief and the observation embedding.

The KL is priced by part (:class:`PartedDreamerV3ModelLoss`): ``x`` at full weight, ``y`` and ``z`` at ``beta``
(Denoised MDP's default 0.25), each with its own free nats. A controllable distractor then leaves ``x`` only
through ``z``, an uncontrolled one through ``y`` or ``z``, and the MIST gate works inside ``x`` (or ``[x, y]``).

To the rest of TorchRL's DreamerV3 (``RSSMRolloutV3``, the losses, ``DreamerEnv``) the three parts are one
``state = [s_x, s_y, s_z]`` and one ``belief = [h_x, h_y, h_z]``: :class:`DenoisedPrior` and
:class:`DenoisedPosterior` split and concatenate them, and their logits are concatenated along the categoricals
(every part has ``num_categoricals`` categoricals of ``num_classes`` classes and ``rnn_hidden_dim`` belief
units, the stock sizes, so ``x`` alone is as large as the stock latent).

This departs from the paper's gradient flow (one RSSM, one KL): ``latent="stock"`` is the paper's path and the
default.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import DreamerV3MLP, RSSMPosteriorV3, RSSMPriorV3
from torchrl.objectives import DreamerV3ModelLoss, categorical_kl_terms

from mist_torchrl import keys
from mist_torchrl.world_model.networks import KeyedModule

__all__ = [
    "ACTOR_BELIEF",
    "ACTOR_INPUTS",
    "ACTOR_STATE",
    "LATENTS",
    "PARTS",
    "AdditiveReward",
    "DenoisedLayout",
    "DenoisedPosterior",
    "DenoisedPrior",
    "LatentView",
    "PartReward",
    "PartedDreamerV3ModelLoss",
    "check_latent",
    "denoised_options",
    "denoised_wiring",
    "make_denoised_rssm",
    "part_view",
]

#: The values of ``latent``: ``"stock"`` (the paper's path, one RSSM), ``"denoised"`` (this module) and ``"repo"``
#: (:mod:`mist_torchrl.world_model.repo`).
LATENTS = ("stock", "denoised", "repo")
#: The latent parts, in the order they are concatenated.
PARTS = ("x", "y", "z")
#: What each part's prior reads: part -> (the other parts whose ``[s, h]`` it reads, whether it reads the action).
DENOISED_READS = {"x": ((), True), "y": ((), False), "z": (("x", "y"), True)}
#: The values of ``actor_input``: the parts the actor and the value read.
ACTOR_INPUTS = ("x", "xy")
#: Keys of the part of ``[state, belief]`` the actor and value read (written by :class:`LatentView`).
ACTOR_STATE, ACTOR_BELIEF = "actor_state", "actor_belief"

_OPTION_DEFAULTS = {"beta": 0.25, "free_nats": None, "actor_input": "x"}


def check_latent(latent: str) -> None:
    """A ``ValueError`` naming ``latent`` and the valid values when it is not one of :data:`LATENTS`."""
    if latent not in LATENTS:
        raise ValueError(f"latent={latent!r} is not a latent; valid values: {', '.join(LATENTS)}")


def denoised_options(options: dict | None, *, free_bits: float) -> dict:
    """The denoised latent's options with their defaults, checked before anything is built.

    ``beta`` (>= 0): KL weight of ``y`` and ``z`` (``x``'s is 1). ``free_nats``: ``None`` (each part gets the
    recipe's ``free_bits``), one number for every part, or ``{"x": .., "y": .., "z": ..}``. ``actor_input``:
    ``"x"`` or ``"xy"``, the parts the actor and the value read.
    """
    options = dict(options or {})
    unknown = sorted(set(options) - set(_OPTION_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown denoised latent options {unknown}; valid options: {sorted(_OPTION_DEFAULTS)}")
    options = {**_OPTION_DEFAULTS, **options}
    beta = float(options["beta"])
    if not beta >= 0:
        raise ValueError(f"denoised beta must be >= 0, got {options['beta']!r}")
    free = options["free_nats"]
    if free is None:
        free = {part: float(free_bits) for part in PARTS}
    elif isinstance(free, (int, float)):
        free = {part: float(free) for part in PARTS}
    else:
        free = dict(free)
        if set(free) != set(PARTS):
            raise ValueError(f"denoised free_nats needs one value per part {list(PARTS)}, got {sorted(free)}")
        free = {part: float(free[part]) for part in PARTS}
    if any(v < 0 for v in free.values()):
        raise ValueError(f"denoised free_nats must be >= 0, got {free}")
    if options["actor_input"] not in ACTOR_INPUTS:
        raise ValueError(f"denoised actor_input={options['actor_input']!r}; valid values: {', '.join(ACTOR_INPUTS)}")
    return {"beta": beta, "free_nats": free, "actor_input": options["actor_input"]}


@dataclass(frozen=True)
class DenoisedLayout:
    """Where each part lies in ``state = [s_x, s_y, s_z]`` and ``belief = [h_x, h_y, h_z]``: every part has
    ``num_categoricals`` categoricals of ``num_classes`` classes and ``rnn_hidden_dim`` belief units."""

    num_categoricals: int
    num_classes: int
    rnn_hidden_dim: int
    parts: tuple[str, ...] = field(default=PARTS)

    @property
    def part_state_dim(self) -> int:
        return self.num_categoricals * self.num_classes

    @property
    def state_dim(self) -> int:
        return len(self.parts) * self.part_state_dim

    @property
    def belief_dim(self) -> int:
        return len(self.parts) * self.rnn_hidden_dim

    def split(self, state: torch.Tensor, belief: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Part name -> ``(s_part, h_part)`` (views of ``state`` / ``belief``)."""
        states = state.split(self.part_state_dim, -1)
        beliefs = belief.split(self.rnn_hidden_dim, -1)
        return {part: (s, h) for part, s, h in zip(self.parts, states, beliefs, strict=True)}

    def split_probs(self, probs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Part name -> that part's slice of a ``[.., state_dim]`` tensor laid out as ``state``."""
        return dict(zip(self.parts, probs.split(self.part_state_dim, -1), strict=True))

    def view(self, state: torch.Tensor, belief: torch.Tensor, parts: str) -> tuple[torch.Tensor, torch.Tensor]:
        """``(state, belief)`` of the parts named in ``parts`` (``"x"`` or ``"xy"``), each concatenated in order."""
        split = self.split(state, belief)
        if len(parts) == 1:
            return split[parts]
        return torch.cat([split[p][0] for p in parts], -1), torch.cat([split[p][1] for p in parts], -1)


class DenoisedPrior(nn.Module):
    """One ``RSSMPriorV3`` per part, as one prior ``(state, belief, action) -> (logits, state, belief)``.

    ``reads`` (default :data:`DENOISED_READS`) says what each part's prior reads besides its own ``(s, h)``: with
    Denoised MDP's, ``x``'s reads ``(s_x, h_x, a)``; ``y``'s ``(s_y, h_y, 0)`` (a constant zero of width 1 for the
    action: TorchRL's block GRU cannot initialise a zero-width input); ``z``'s ``(s_z, h_z, [a, s_x, h_x, s_y, h_y])``.
    ``detach_context``: the other parts' ``[s, h]`` are read detached (no gradient flows back into them).
    The logits ``[.., parts * num_categoricals, num_classes]`` are the parts' concatenated along the categoricals.
    It has the attributes and step methods (``_belief_and_logits``, ``_update_belief``) of an ``RSSMPriorV3``
    that TorchRL's tensor rollout and :class:`~mist_torchrl.policies.MistStateTransform` call.
    """

    def __init__(self, *, layout: DenoisedLayout, action_dim: int, hidden_dim: int, unimix: float,
                 recurrent_model: str, num_blocks: int, norm_eps: float, reads: dict | None = None,
                 detach_context: bool = False):
        super().__init__()
        self.layout = layout
        self.reads = dict(DENOISED_READS if reads is None else reads)
        if set(self.reads) != set(layout.parts):
            raise ValueError(f"DenoisedPrior reads {sorted(self.reads)} do not name the parts {list(layout.parts)}")
        self.detach_context = detach_context
        sizes = {"hidden_dim": hidden_dim, "rnn_hidden_dim": layout.rnn_hidden_dim,
                     "num_categoricals": layout.num_categoricals, "num_classes": layout.num_classes, "unimix": unimix,
                     "recurrent_model": recurrent_model, "num_blocks": num_blocks, "norm_eps": norm_eps}
        part_dim = layout.part_state_dim + layout.rnn_hidden_dim
        inputs = {part: (action_dim if acts else 0) + len(context) * part_dim or 1  # width 1: y's constant zero
                  for part, (context, acts) in self.reads.items()}
        self.priors = nn.ModuleDict({
            part: RSSMPriorV3(action_shape=torch.Size([inputs[part]]), action_dim=inputs[part], **sizes)
            for part in layout.parts})
        self.num_categoricals = len(layout.parts) * layout.num_categoricals
        self.num_classes, self.unimix = layout.num_classes, unimix
        self.rnn_hidden_dim = layout.belief_dim
        self.action_shape = torch.Size([action_dim])

    def _inputs(self, state, belief, action) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        split = self.layout.split(state, belief)
        action = action.to(belief.dtype) if not action.is_floating_point() else action
        out = {}
        for part, (context, acts) in self.reads.items():
            read = [action] if acts else []
            for other in context:
                s, h = split[other]
                read += [s.detach(), h.detach()] if self.detach_context else [s, h]
            out[part] = (*split[part], torch.cat(read, -1) if read else belief.new_zeros(*belief.shape[:-1], 1))
        return out

    def _belief_and_logits(self, state, belief, action) -> tuple[torch.Tensor, torch.Tensor]:
        """``(prior logits, next belief)`` without sampling (what ``RSSMRolloutV3``'s tensor path calls)."""
        outs = [self.priors[p]._belief_and_logits(*args) for p, args in self._inputs(state, belief, action).items()]
        return torch.cat([o[0] for o in outs], -2), torch.cat([o[1] for o in outs], -1)

    def _update_belief(self, state, belief, action) -> torch.Tensor:
        """The next belief alone (the recurrent cells, no prior head)."""
        return torch.cat([self.priors[p]._update_belief(*args)
                          for p, args in self._inputs(state, belief, action).items()], -1)

    def forward(self, state, belief, action) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        outs = [self.priors[p](*args) for p, args in self._inputs(state, belief, action).items()]
        return tuple(torch.cat([o[i] for o in outs], -2 if i == 0 else -1) for i in range(3))


class DenoisedPosterior(nn.Module):
    """Three ``RSSMPosteriorV3``, one per part, as one posterior ``(belief, embedding) -> (logits, state)``: each
    part's reads its own belief and the observation embedding."""

    def __init__(self, *, layout: DenoisedLayout, obs_embed_dim: int, hidden_dim: int, unimix: float,
                 norm_eps: float):
        super().__init__()
        self.layout = layout
        self.posteriors = nn.ModuleDict({
            part: RSSMPosteriorV3(hidden_dim=hidden_dim, num_categoricals=layout.num_categoricals,
                                  num_classes=layout.num_classes, rnn_hidden_dim=layout.rnn_hidden_dim,
                                  obs_embed_dim=obs_embed_dim, use_rms_norm=True, norm_eps=norm_eps, unimix=unimix)
            for part in layout.parts})
        self.num_categoricals = len(layout.parts) * layout.num_categoricals
        self.num_classes, self.unimix = layout.num_classes, unimix

    def _logits(self, belief: torch.Tensor, obs_embedding: torch.Tensor) -> torch.Tensor:
        beliefs = belief.split(self.layout.rnn_hidden_dim, -1)
        return torch.cat([self.posteriors[p]._logits(h, obs_embedding) for p, h in zip(self.layout.parts, beliefs)], -2)

    def forward(self, belief: torch.Tensor, obs_embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        beliefs = belief.split(self.layout.rnn_hidden_dim, -1)
        outs = [self.posteriors[p](h, obs_embedding) for p, h in zip(self.layout.parts, beliefs)]
        return torch.cat([o[0] for o in outs], -2), torch.cat([o[1] for o in outs], -1)


class AdditiveReward(nn.Module):
    """``(state, belief) -> (r_x + r_y, r_x, r_y)``: one scalar ``DreamerV3MLP`` head per reward part, each on its
    own part's ``[s, h]``.

    Scalar heads rather than DreamerV3's two-hot logits: a sum of two categorical distributions is not one, so the
    world model fits ``r_x + r_y`` with TorchRL's symlog squared error (``DreamerV3ModelLoss(reward_two_hot=False)``).
    """

    def __init__(self, *, layout: DenoisedLayout, hidden_dim: int, norm_eps: float):
        super().__init__()
        self.layout = layout
        feat = layout.part_state_dim + layout.rnn_hidden_dim
        self.heads = nn.ModuleDict({part: DreamerV3MLP(feat, 1, depth=1, num_cells=hidden_dim, outscale=0.0,
                                                       norm_eps=norm_eps) for part in ("x", "y")})

    def part(self, name: str, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        """``r_name`` ``[.., 1]`` from that part of ``(state, belief)`` alone."""
        s, h = self.layout.split(state, belief)[name]
        return self.heads[name](s, h)

    def forward(self, state: torch.Tensor, belief: torch.Tensor):
        r_x, r_y = self.part("x", state, belief), self.part("y", state, belief)
        return r_x + r_y, r_x, r_y


class PartReward(nn.Module):
    """``(state, belief) -> r_part`` of an :class:`AdditiveReward`: imagination's reward (``part="x"``)."""

    def __init__(self, reward: AdditiveReward, *, part: str = "x"):
        super().__init__()
        self.reward, self.part = reward, part

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return self.reward.part(self.part, state, belief)


class LatentView(TensorDictModuleBase):
    """Reads ``state`` / ``belief``, writes :data:`ACTOR_STATE` / :data:`ACTOR_BELIEF`: the parts ``parts``
    (``"x"`` or ``"xy"``) of the latent, what the actor and the value (or the MIST mask in front of them) read."""

    def __init__(self, layout: DenoisedLayout, *, parts: str):
        super().__init__()
        if parts not in ACTOR_INPUTS:
            raise ValueError(f"LatentView parts={parts!r}; valid values: {', '.join(ACTOR_INPUTS)}")
        self.layout, self.parts = layout, parts
        self.in_keys, self.out_keys = [keys.STATE, keys.BELIEF], [ACTOR_STATE, ACTOR_BELIEF]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state, belief = self.layout.view(tensordict.get(keys.STATE), tensordict.get(keys.BELIEF), self.parts)
        tensordict.set(ACTOR_STATE, state)
        tensordict.set(ACTOR_BELIEF, belief)
        return tensordict


class PartedDreamerV3ModelLoss(DreamerV3ModelLoss):
    """TorchRL's ``DreamerV3ModelLoss`` with its KL priced by latent part.

    Every term but the KL is TorchRL's. The dynamics and representation KL terms (``kl_mode="separate"``) are
    computed per part, each from that part's slice of the ``prior_logits`` / ``posterior_logits`` the world model
    writes (TorchRL's ``categorical_kl_terms``, with the part's free nats), and summed with the part's weight:
    ``x`` 1, ``y`` and ``z`` ``beta``. They replace the stock terms under the same keys
    (``loss_model_dynamic`` / ``loss_model_representation``), so ``DreamerV3Loss`` and the optimiser see the same
    outputs; ``kl_x`` / ``kl_y`` / ``kl_z`` (each part's representation KL before its free nats) are logged beside.

    Keyword Args:
        layout: the latent's :class:`DenoisedLayout`.
        beta: weight of the ``y`` and ``z`` KL (``x``'s is 1); or ``part_weights``: part name -> weight.
        free_nats: part name -> free nats.
        detach_output: as TorchRL's (the world model's output is returned detached); the stock KL is computed from
            a live output, so the flag is applied here, after the per-part KL.
        The rest go to ``DreamerV3ModelLoss`` (``kl_mode`` must be ``"separate"``; ``free_bits`` is unused).
    """

    def __init__(self, world_model, *, layout: DenoisedLayout, free_nats: dict[str, float], beta: float | None = None,
                 part_weights: dict[str, float] | None = None, detach_output: bool = True, **kwargs):
        if kwargs.get("kl_mode", "separate") != "separate":
            raise ValueError(f"PartedDreamerV3ModelLoss prices DreamerV3's separate KL terms; kl_mode="
                             f"{kwargs['kl_mode']!r} is not supported (valid: 'separate')")
        kwargs.update(kl_mode="separate", free_bits=0.0)
        super().__init__(world_model, detach_output=False, **kwargs)
        self.layout = layout
        if (beta is None) == (part_weights is None):
            raise ValueError("PartedDreamerV3ModelLoss takes one of beta (Denoised MDP's pricing) or part_weights")
        weights = {"x": 1.0, "y": beta, "z": beta} if part_weights is None else part_weights
        self.part_weights = {part: float(weights[part]) for part in layout.parts}
        self.free_nats = {part: float(free_nats[part]) for part in layout.parts}
        self.detach_parts_output = detach_output

    def part_weight(self, part: str) -> float | torch.Tensor:
        """The weight of ``part``'s KL terms in this update."""
        return self.part_weights[part]

    def forward(self, tensordict: TensorDictBase):
        td_out, out = super().forward(tensordict)
        prior = out.get(("next", self.tensor_keys.prior_logits))
        posterior = out.get(("next", self.tensor_keys.posterior_logits))
        c = self.layout.num_categoricals
        dynamic, representation = 0.0, 0.0
        for i, part in enumerate(self.layout.parts):
            post_p, prior_p = posterior[..., i * c:(i + 1) * c, :], prior[..., i * c:(i + 1) * c, :]
            dyn, rep = categorical_kl_terms(post_p, prior_p, free_nats=self.free_nats[part], unimix=self.unimix)
            weight = self.part_weight(part)
            dynamic = dynamic + weight * dyn
            representation = representation + weight * rep
            with torch.no_grad():
                _, raw = categorical_kl_terms(post_p, prior_p, free_nats=0.0, unimix=self.unimix)
            td_out.set(f"kl_{part}", raw.detach())
        td_out.set("loss_model_dynamic", (self.lambda_kl * self.lambda_dynamic * dynamic).unsqueeze(-1))
        td_out.set("loss_model_representation",
                   (self.lambda_kl * self.lambda_representation * representation).unsqueeze(-1))
        return td_out, out.data if self.detach_parts_output else out


def make_denoised_rssm(*, layout: DenoisedLayout, action_dim: int, obs_embed_dim: int, hidden_dim: int,
                       unimix: float, recurrent_model: str, num_blocks: int, norm_eps: float,
                       ) -> tuple[DenoisedPrior, DenoisedPosterior, AdditiveReward, DreamerV3MLP]:
    """``(prior, posterior, reward, continuation_net)`` of a denoised latent: :class:`DenoisedPrior`,
    :class:`DenoisedPosterior`, the :class:`AdditiveReward` heads and a one-layer continuation head on the whole
    ``[state, belief]`` (a world-model head, like the decoder)."""
    prior = DenoisedPrior(layout=layout, action_dim=action_dim, hidden_dim=hidden_dim, unimix=unimix,
                          recurrent_model=recurrent_model, num_blocks=num_blocks, norm_eps=norm_eps)
    posterior = DenoisedPosterior(layout=layout, obs_embed_dim=obs_embed_dim, hidden_dim=hidden_dim, unimix=unimix,
                                  norm_eps=norm_eps)
    reward = AdditiveReward(layout=layout, hidden_dim=hidden_dim, norm_eps=norm_eps)
    continuation = DreamerV3MLP(layout.state_dim + layout.belief_dim, 1, depth=1, num_cells=hidden_dim,
                                norm_eps=norm_eps)
    return prior, posterior, reward, continuation


def part_view(layout: DenoisedLayout, parts: str) -> dict:
    """What :func:`~mist_torchrl.world_model.dreamer.make_actor_value` takes to read the parts ``parts`` of the
    latent: their sizes, the :class:`LatentView` and the whole latent's sizes."""
    return {"state_dim": len(parts) * layout.part_state_dim, "belief_dim": len(parts) * layout.rnn_hidden_dim,
                "view": LatentView(layout, parts=parts), "latent_dims": (layout.state_dim, layout.belief_dim)}


def denoised_wiring(layout, options: dict | None, reward_net: nn.Module, *, state_dim: int,
                     belief_dim: int) -> tuple[dict, KeyedModule | None, dict | None]:
    """What a denoised latent hands :func:`~mist_torchrl.world_model.dreamer.make_actor_value` (the part view and sizes), :func:`~mist_torchrl.world_model.dreamer.make_imagination_env`
    (``r_x`` alone as the reward) and the model loss (the per-part KL pricing); on the stock latent
    (``layout=None``) the whole latent's sizes and ``None`` for the other two."""
    if layout is None:
        return {"state_dim": state_dim, "belief_dim": belief_dim}, None, None

    read = options["actor_input"]
    reward = KeyedModule(PartReward(reward_net, part="x"), in_keys=[keys.STATE, keys.BELIEF], out_keys=[keys.REWARD])
    pricing = {"layout": layout, "beta": options["beta"], "free_nats": options["free_nats"], "actor_parts": read}
    return part_view(layout, read), reward, pricing
