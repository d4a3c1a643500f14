"""The latents of :func:`~mist_torchrl.world_model.make_dreamer_v3` by name (``latent=``): ``"stock"`` (the paper's
path, one RSSM), ``"denoised"`` (:mod:`~mist_torchrl.world_model.denoised`) and ``"repo"``
(:mod:`~mist_torchrl.world_model.repo`). What ``make_dreamer_v3`` asks of a parted latent: its layout and options
(:func:`latent_setup`), its networks (:func:`latent_networks`) and what the actor, imagination and the losses read
(:func:`latent_wiring`)."""

from __future__ import annotations

import functools

from torch import nn

from mist_torchrl.world_model.denoised import (
    DenoisedLayout,
    PartedDreamerV3ModelLoss,
    check_latent,
    denoised_options,
    denoised_wiring,
    make_denoised_rssm,
    part_view,
)
from mist_torchrl.world_model.repo import (
    REPO_PARTS,
    PartDetachedDecoder,
    PartImaginationPrior,
    RePoModelLoss,
    make_repo_rssm,
    repo_options,
)

__all__ = ["latent_networks", "latent_setup", "latent_spec", "latent_wiring"]


def latent_spec(latent: str, options: dict | None) -> dict:
    """The agent spec's ``dreamer`` entries of a latent (``latent``, and its options under its own name) from the
    recipe's ``mist.latent`` and ``mist.<latent>`` (``options``): nothing for ``"stock"``, so that the stock spec
    stays as it was (checkpoints, figures)."""
    if latent == "stock":
        return {}
    return {"latent": latent, latent: dict(options or {})}


def latent_setup(*, latent: str, denoised: dict | None, repo: dict | None, obs_shape: tuple[int, ...],
                 free_bits: float, independent_blocks: bool, num_categoricals: int, num_classes: int,
                 rnn_hidden_dim: int) -> tuple[DenoisedLayout | None, dict | None]:
    """``(layout, options)`` of a parted latent (``(None, None)`` for ``"stock"``), every unsupported combination
    refused before anything is built: an unknown latent, one latent's options given with another, pixels,
    independent blocks, a bad option."""
    check_latent(latent)
    for name, given in (("denoised", denoised), ("repo", repo)):
        if given and latent != name:
            raise ValueError(f"{name} options {sorted(given)} were given with latent={latent!r}; they apply to "
                             f"latent={name!r} only")
    if latent == "stock":
        return None, None
    if len(obs_shape) == 3:
        raise ValueError(f"latent={latent!r} supports vector observations only; got pixels of shape "
                         f"{tuple(obs_shape)} (use latent='stock', or a vector observation)")
    if independent_blocks:
        raise ValueError(f"latent={latent!r} does not support independent_blocks=True (each part has its own "
                         "block GRU already); use independent_blocks=False, or latent='stock'")
    sizes = {"num_categoricals": num_categoricals, "num_classes": num_classes, "rnn_hidden_dim": rnn_hidden_dim}
    if latent == "denoised":
        return DenoisedLayout(**sizes), denoised_options(denoised, free_bits=free_bits)
    return DenoisedLayout(**sizes, parts=REPO_PARTS), {**repo_options(repo), "actor_input": "x"}


def latent_networks(latent: str, layout: DenoisedLayout, *, decoder: nn.Module, num_reward_bins: int, **rssm):
    """``(decoder, prior, posterior, reward_net, reward_decoder, continuation_net)`` of a parted latent; ``rssm``:
    ``action_dim``, ``obs_embed_dim``, ``hidden_dim``, ``unimix``, ``recurrent_model``, ``num_blocks``,
    ``norm_eps``. ``reward_decoder`` is ``None`` for the denoised latent's additive scalar reward; the repo latent's
    decoder reads ``x`` detached."""
    if latent == "denoised":
        prior, posterior, reward, continuation = make_denoised_rssm(layout=layout, **rssm)
        return decoder, prior, posterior, reward, None, continuation
    prior, posterior, reward, reward_decoder, continuation = make_repo_rssm(layout=layout,
                                                                           num_reward_bins=num_reward_bins, **rssm)
    return PartDetachedDecoder(decoder, layout, detached=("x",)), prior, posterior, reward, reward_decoder, continuation


def latent_wiring(latent: str, layout: DenoisedLayout | None, options: dict | None, *, reward_net: nn.Module,
                  prior_net: nn.Module, state_dim: int, belief_dim: int, free_bits: float):
    """``(view, imagination_reward, imagination_prior, pricing)``: what :func:`~mist_torchrl.world_model.dreamer.
    make_actor_value` reads (the part view and its sizes), :func:`~mist_torchrl.world_model.dreamer.
    make_imagination_env`'s reward model and transition (``None``: the stock ones) and
    :func:`~mist_torchrl.world_model.dreamer.make_losses`'s ``parted`` (``None`` on the stock latent:
    ``{"model_loss", "layout", "actor_parts"}``, ``model_loss`` a constructor of the model loss taking the world
    model and DreamerV3's loss keywords)."""
    if layout is None or latent == "denoised":
        view, reward, pricing = denoised_wiring(layout, options, reward_net, state_dim=state_dim,
                                                belief_dim=belief_dim)
        if layout is None:
            return view, None, None, None
        model_loss = functools.partial(PartedDreamerV3ModelLoss, layout=layout, beta=pricing["beta"],
                                       free_nats=pricing["free_nats"], reward_two_hot=False)
        return view, reward, None, {**pricing, "model_loss": model_loss}
    model_loss = functools.partial(RePoModelLoss, layout=layout, epsilon=options["epsilon"],
                                   beta_init=options["beta_init"], beta_lr=options["beta_lr"], free_bits=free_bits)
    return (part_view(layout, "x"), None, PartImaginationPrior(prior_net, part="x"),
            {"layout": layout, "actor_parts": "x", "model_loss": model_loss})
