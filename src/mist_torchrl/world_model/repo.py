"""A budgeted task part, after RePo (Zhu et al. 2023, code zchuning/repo): ``latent="repo"`` of
:func:`~mist_torchrl.world_model.make_dreamer_v3`.

Two latent parts, each its own TorchRL ``RSSMPriorV3`` / ``RSSMPosteriorV3`` (the machinery of
:mod:`mist_torchrl.world_model.denoised`, with the parts ``("x", "z")``):

- ``x``, the task part: its prior reads ``x`` and the action; the reward head (DreamerV3's two-hot head) and the
  continuation head read ``x`` alone; imagination rolls ``x`` alone (:class:`PartImaginationPrior`) and the actor,
  the value and the MIST mask read ``x``. The decoder reads ``x`` detached, so ``x`` is trained by the reward, the
  continuation, the replay value loss and its own KL, not by the reconstruction.
- ``z``, the rest: its prior reads ``z``, the action and ``x`` detached (``x``'s prior gets nothing from ``z``);
  the decoder reads ``[x.detach(), z]``; its KL is at weight 1 with the recipe's free bits.

``x``'s KL is held under a budget ``epsilon`` nats by a dual variable (:class:`RePoModelLoss`): the KL terms of
``x`` are weighted by ``beta = exp(log_beta)`` (detached, no free nats), and after each forward with gradients
``log_beta`` takes one Adam step on ``-log_beta * (KL_x - epsilon)`` (``KL_x``: the batch mean of the per-step KL
summed over the categoricals, detached): ``beta`` grows while ``KL_x > epsilon`` and shrinks below. RePo balances
its KL 5/6 on the prior side; here the stock DreamerV3 split is kept (``loss.dyn`` 1.0 / ``rep`` 0.1, 0.91 on the
prior side), its total weight ``1.1 beta`` absorbed by ``beta``. ``log_beta`` and its Adam moments are buffers of
the loss, saved in checkpoints with it.

Departures from RePo: RePo has no decoder at all (its observation model is a probe on detached features); here
the rest part ``z`` is a full DreamerV3 reconstruction model, and the encoder is shared by both posteriors, so the
reconstruction trains the embedding ``x``'s posterior reads (not ``x``'s prior or posterior networks). The paper's
path is ``latent="stock"``, the default.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import DreamerV3MLP, SymExpTwoHot

from mist_torchrl.world_model.denoised import DenoisedLayout, DenoisedPosterior, DenoisedPrior, PartedDreamerV3ModelLoss

__all__ = ["REPO_PARTS", "REPO_READS", "PartDetachedDecoder", "PartHead", "PartImaginationPrior", "RePoModelLoss",
           "make_repo_rssm", "repo_options"]

#: The latent parts of ``latent="repo"``, in the order they are concatenated.
REPO_PARTS = ("x", "z")
#: What each part's prior reads besides its own ``(s, h)`` (the other parts read detached): see ``DenoisedPrior``.
REPO_READS = {"x": ((), True), "z": (("x",), True)}

_OPTION_DEFAULTS = {"epsilon": 0.5, "beta_init": 1e-5, "beta_lr": 1e-4}
_OPTION_VALID = {"epsilon": "a KL budget in nats > 0", "beta_init": "the dual variable's start > 0",
                 "beta_lr": "the dual variable's Adam learning rate > 0"}


def repo_options(options: dict | None) -> dict:
    """The repo latent's options with their defaults, checked before anything is built.

    ``epsilon`` (> 0): the budget of ``x``'s KL in nats per step. ``beta_init`` (> 0): the dual variable's start
    (RePo's 1e-5). ``beta_lr`` (> 0): its Adam learning rate (RePo's 1e-4).
    """
    options = dict(options or {})
    unknown = sorted(set(options) - set(_OPTION_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown repo latent options {unknown}; valid options: {sorted(_OPTION_DEFAULTS)}")
    out = {}
    for name, default in _OPTION_DEFAULTS.items():
        value = options.get(name, default)
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
        if not ok:
            raise ValueError(f"repo {name}={value!r} is not valid; valid: {_OPTION_VALID[name]}")
        out[name] = float(value)
    return out


class PartHead(nn.Module):
    """``(state, belief) -> net(s_part, h_part)``: a head on one part of the latent (``x``'s reward and
    continuation)."""

    def __init__(self, net: nn.Module, layout: DenoisedLayout, *, part: str = "x"):
        super().__init__()
        self.net, self.layout, self.part = net, layout, part

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return self.net(*self.layout.split(state, belief)[self.part])


class PartDetachedDecoder(nn.Module):
    """``(state, belief) -> decoder(state, belief)`` with the parts ``detached`` read detached: the decoder sees them
    but sends them no gradient."""

    def __init__(self, decoder: nn.Module, layout: DenoisedLayout, *, detached: tuple[str, ...] = ("x",)):
        super().__init__()
        self.decoder, self.layout, self.detached = decoder, layout, tuple(detached)

    def forward(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        split = self.layout.split(state, belief)
        read = {p: (s.detach(), h.detach()) if p in self.detached else (s, h) for p, (s, h) in split.items()}
        return self.decoder(torch.cat([read[p][0] for p in self.layout.parts], -1),
                            torch.cat([read[p][1] for p in self.layout.parts], -1))


class PartImaginationPrior(nn.Module):
    """Imagination's transition: ``part``'s own ``RSSMPriorV3`` steps that part (it reads nothing but itself and the
    action); every other part is held at its start. What reads imagination (actor, value, reward, continuation)
    reads ``part`` alone, so the held parts change nothing but the cost."""

    def __init__(self, prior: DenoisedPrior, *, part: str = "x"):
        super().__init__()
        if prior.reads[part][0]:
            raise ValueError(f"PartImaginationPrior: part {part!r} reads {prior.reads[part][0]}; it must read only "
                             "itself and the action to be rolled alone")
        self.prior, self.part, self.layout = prior, part, prior.layout

    def forward(self, state, belief, action) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        split = self.layout.split(state, belief)
        action = action.to(belief.dtype) if not action.is_floating_point() else action
        logits, s_next, h_next = self.prior.priors[self.part](*split[self.part], action)
        split[self.part] = (s_next, h_next)
        return (logits, torch.cat([split[p][0] for p in self.layout.parts], -1),
                torch.cat([split[p][1] for p in self.layout.parts], -1))


class RePoModelLoss(PartedDreamerV3ModelLoss):
    """The per-part KL of :class:`~mist_torchrl.world_model.denoised.PartedDreamerV3ModelLoss` with ``x``'s weight
    a dual variable holding ``KL_x`` under ``epsilon`` (RePo's constrained world model).

    ``x``'s KL terms (dynamics and representation, TorchRL's split, no free nats) are weighted by ``beta =
    exp(log_beta)``, detached; ``z``'s at 1 with ``free_nats``. After each forward with gradients enabled
    (:meth:`dual_update`), ``log_beta`` takes one Adam step (torch's defaults: betas 0.9 / 0.999, eps 1e-8) on
    ``-log_beta * (KL_x - epsilon)``, ``KL_x`` the batch mean of the raw KL (``kl_x``). ``log_beta``, the Adam
    moments and its step count are buffers (checkpointed with the loss; a compiled step's warm-up restores them).
    Writes ``repo_beta`` (the weight used in this forward) beside ``kl_x`` / ``kl_z``.

    Keyword Args:
        layout: the latent's :class:`~mist_torchrl.world_model.denoised.DenoisedLayout` (parts ``x``, ``z``).
        epsilon, beta_init, beta_lr: see :func:`repo_options`.
        free_bits: the free nats of ``z``'s KL.
        The rest go to :class:`~mist_torchrl.world_model.denoised.PartedDreamerV3ModelLoss`.
    """

    def __init__(self, world_model, *, layout: DenoisedLayout, epsilon: float, beta_init: float, beta_lr: float,
                 free_bits: float, **kwargs):
        super().__init__(world_model, layout=layout, part_weights={"x": 1.0, "z": 1.0},
                         free_nats={"x": 0.0, "z": float(free_bits)}, **kwargs)
        self.epsilon, self.beta_lr = float(epsilon), float(beta_lr)
        self.adam_betas, self.adam_eps = (0.9, 0.999), 1e-8
        self.register_buffer("log_beta", torch.tensor(math.log(beta_init)))
        self.register_buffer("dual_exp_avg", torch.zeros(()))
        self.register_buffer("dual_exp_avg_sq", torch.zeros(()))
        self.register_buffer("dual_step", torch.zeros(()))

    @property
    def beta(self) -> torch.Tensor:
        """``exp(log_beta)``, detached."""
        return self.log_beta.detach().exp()

    def part_weight(self, part: str) -> float | torch.Tensor:
        return self.beta if part == "x" else self.part_weights[part]

    @torch.no_grad()
    def dual_update(self, kl_x: torch.Tensor) -> None:
        """One Adam step of ``log_beta`` on ``-log_beta * (kl_x - epsilon)`` (gradient ``epsilon - kl_x``),
        the arithmetic of ``torch.optim.Adam``."""
        grad = (self.epsilon - kl_x.detach().float()).to(self.log_beta.dtype)
        (b1, b2), step = self.adam_betas, self.dual_step.add_(1)
        self.dual_exp_avg.lerp_(grad, 1 - b1)
        self.dual_exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1 - b2)
        bias1, bias2 = 1 - b1 ** step, 1 - b2 ** step
        denominator = (self.dual_exp_avg_sq.sqrt() / bias2.sqrt()).add_(self.adam_eps)
        self.log_beta.sub_(self.beta_lr / bias1 * self.dual_exp_avg / denominator)

    def forward(self, tensordict: TensorDictBase):
        beta = self.beta
        td_out, out = super().forward(tensordict)
        td_out.set("repo_beta", beta)
        if torch.is_grad_enabled():
            self.dual_update(td_out.get("kl_x"))
        return td_out, out


def make_repo_rssm(*, layout: DenoisedLayout, action_dim: int, obs_embed_dim: int, hidden_dim: int, unimix: float,
                   recurrent_model: str, num_blocks: int, norm_eps: float, num_reward_bins: int):
    """``(prior, posterior, reward_net, reward_decoder, continuation_net)`` of a repo latent: a ``DenoisedPrior``
    with :data:`REPO_READS` (``z`` reading ``x`` detached), a ``DenoisedPosterior``, and DreamerV3's one-layer
    two-hot reward head (``SymExpTwoHot`` decoding) and continuation head, both on ``x``'s ``[s, h]`` alone
    (:class:`PartHead`); created in that order."""
    prior = DenoisedPrior(layout=layout, action_dim=action_dim, hidden_dim=hidden_dim, unimix=unimix,
                          recurrent_model=recurrent_model, num_blocks=num_blocks, norm_eps=norm_eps, reads=REPO_READS,
                          detach_context=True)
    posterior = DenoisedPosterior(layout=layout, obs_embed_dim=obs_embed_dim, hidden_dim=hidden_dim, unimix=unimix,
                                  norm_eps=norm_eps)
    feat = layout.part_state_dim + layout.rnn_hidden_dim
    mlp = {"depth": 1, "num_cells": hidden_dim, "norm_eps": norm_eps}
    reward = PartHead(DreamerV3MLP(feat, num_reward_bins, outscale=0.0, **mlp), layout)
    continuation = PartHead(DreamerV3MLP(feat, 1, **mlp), layout)
    return prior, posterior, reward, SymExpTwoHot(num_reward_bins), continuation
