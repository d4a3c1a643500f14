"""Independent latent blocks for TorchRL's DreamerV3 RSSM (an independent-mechanism prior).

Why: a coordinate mask can only drop a distractor if some coordinates hold the
task's factors and no others. In TorchRL's stock ``RSSMPriorV3`` every latent
coordinate is a function of the whole previous latent (the block GRU's input
projections, the prior head and the posterior head are dense), and on the
built-in POMDP every belief block encodes every factor (probe R^2 0.3-0.9 for
all six factors in each of the 8 blocks). Cutting the latent into ``K`` blocks
that evolve independently makes the prior reward a latent in which each
independent process of the world sits in its own block(s): the prior of block
``k`` can only predict block ``k`` from block ``k``.

What: :func:`make_independent_blocks` changes nothing but weights and norms of
an existing ``RSSMPriorV3`` (``recurrent_model="block_gru"``) and
``RSSMPosteriorV3`` (``use_rms_norm=True``), in place, so TorchRL's rollout,
imagination and losses run unchanged:

* block ``k`` = the ``k``-th slice of the belief ``h`` and the ``k``-th group of
  categoricals of the state ``z``;
* the GRU update of block ``k`` reads block ``k`` of ``h`` and ``z`` and the
  (shared) action; the prior of ``z_k`` reads ``h_k``; the posterior of ``z_k``
  reads ``h_k`` and the whole observation embedding (the encoder decides what
  reaches which block);
* dense weights get a fixed 0/1 mask (``torch.nn.utils.parametrize``), and the
  RMS norms that mixed the blocks' scales are replaced by per-block RMS norms
  with the same learned weights. Cross-block derivatives are exactly zero.

The observation decoder, reward and continuation heads still read the whole
latent; only the dynamics are factorised.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils import parametrize
from torchrl.modules import RSSMPosteriorV3, RSSMPriorV3

__all__ = ["GroupRMSNorm", "WeightMask", "latent_blocks", "make_block_dependencies", "make_independent_blocks"]


class WeightMask(nn.Module):
    """Parametrization ``W -> W * mask`` with a fixed 0/1 mask."""

    def __init__(self, mask: torch.Tensor):
        super().__init__()
        self.register_buffer("mask", mask)

    def forward(self, weight: torch.Tensor) -> torch.Tensor:
        return weight * self.mask


class GroupRMSNorm(nn.Module):
    """RMS norm over each of ``groups`` equal slices of the last dim, learned per-feature scale."""

    def __init__(self, weight: nn.Parameter, *, groups: int, eps: float):
        super().__init__()
        if weight.shape[0] % groups:
            raise ValueError(f"{weight.shape[0]} features do not split into {groups} groups")
        self.weight, self.groups, self.eps = weight, groups, eps

    def forward(self, value: torch.Tensor) -> torch.Tensor:
        dtype = value.dtype
        grouped = value.float().unflatten(-1, (self.groups, -1))
        grouped = grouped * torch.rsqrt(grouped.square().mean(-1, keepdim=True) + self.eps)
        return (grouped.flatten(-2) * self.weight.float()).to(dtype)


def _group_of(n: int, k: int) -> torch.Tensor:
    return torch.arange(n) // (n // k)


def _block_diagonal(n_out: int, n_in: int, k: int) -> torch.Tensor:
    return (_group_of(n_out, k)[:, None] == _group_of(n_in, k)[None, :]).float()


def _block_reads(n_out: int, n_in: int, reads: torch.Tensor) -> torch.Tensor:
    """0/1 ``[n_out, n_in]``: output group ``i`` reads input group ``j`` where ``reads[i, j]``."""
    k = reads.shape[0]
    return reads[_group_of(n_out, k)[:, None], _group_of(n_in, k)[None, :]].float()


def _mask_linear(linear: nn.Linear, mask: torch.Tensor) -> None:
    parametrize.register_parametrization(linear, "weight", WeightMask(mask.to(linear.weight.device)))


def _group_norms(sequential: nn.Sequential, k: int) -> None:
    for i, layer in enumerate(sequential):
        if type(layer).__name__ == "_DreamerV3RMSNorm":
            sequential[i] = GroupRMSNorm(layer.weight, groups=k, eps=layer.eps)


def latent_blocks(*, state_dim: int, belief_dim: int, num_blocks: int) -> torch.Tensor:
    """Block index of every coordinate of ``[state, belief]`` (``[state_dim + belief_dim]`` long)."""
    return torch.cat([_group_of(state_dim, num_blocks), _group_of(belief_dim, num_blocks)])


def make_independent_blocks(prior: RSSMPriorV3, posterior: RSSMPosteriorV3, *, num_blocks: int) -> None:
    """Factorise a DreamerV3 prior / posterior pair into ``num_blocks`` independent blocks, in place.

    :func:`make_block_dependencies` with the identity matrix: block ``k`` reads only block ``k``.

    Examples:
        >>> from torchrl.modules import RSSMPosteriorV3, RSSMPriorV3
        >>> prior = RSSMPriorV3(action_shape=(2,), action_dim=2, hidden_dim=8, rnn_hidden_dim=8,
        ...                     num_categoricals=4, num_classes=2, recurrent_model="block_gru", num_blocks=4)
        >>> posterior = RSSMPosteriorV3(hidden_dim=8, num_categoricals=4, num_classes=2, rnn_hidden_dim=8,
        ...                             obs_embed_dim=3, use_rms_norm=True)
        >>> make_independent_blocks(prior, posterior, num_blocks=4)
    """
    make_block_dependencies(prior, posterior, reads=torch.eye(num_blocks, dtype=torch.bool))


def make_block_dependencies(prior: RSSMPriorV3, posterior: RSSMPosteriorV3, *, reads: torch.Tensor) -> None:
    """Restrict which latent blocks each block of a DreamerV3 prior / posterior pair reads, in place.

    Args:
        prior: a ``RSSMPriorV3`` built with ``recurrent_model="block_gru"`` and ``num_blocks = K``.
        posterior: its ``RSSMPosteriorV3``, built with ``use_rms_norm=True``.
        reads: boolean ``[K, K]``; ``reads[i, j]``: the GRU update, prior and posterior of block
            ``i`` read block ``j`` of the previous latent. The diagonal must be set. Every block reads
            the action and the whole observation embedding.

    Raises:
        ValueError: a size that does not split, or a module built without the parts above.

    Examples:
        >>> from torchrl.modules import RSSMPosteriorV3, RSSMPriorV3
        >>> prior = RSSMPriorV3(action_shape=(2,), action_dim=2, hidden_dim=8, rnn_hidden_dim=8,
        ...                     num_categoricals=4, num_classes=2, recurrent_model="block_gru", num_blocks=4)
        >>> posterior = RSSMPosteriorV3(hidden_dim=8, num_categoricals=4, num_classes=2, rnn_hidden_dim=8,
        ...                             obs_embed_dim=3, use_rms_norm=True)
        >>> reads = torch.eye(4, dtype=torch.bool)
        >>> reads[1, 0] = True  # block 1 also reads block 0
        >>> make_block_dependencies(prior, posterior, reads=reads)
    """
    reads = torch.as_tensor(reads, dtype=torch.bool)
    k = reads.shape[0]
    if reads.shape != (k, k) or not bool(reads.diagonal().all()):
        raise ValueError(f"reads must be a square boolean [num_blocks, num_blocks] matrix with a true diagonal, "
                         f"got shape {tuple(reads.shape)}")
    if getattr(prior, "recurrent_model", None) != "block_gru" or prior.rnn.num_blocks != k:
        raise ValueError(f"make_independent_blocks needs an RSSMPriorV3 with recurrent_model='block_gru' and "
                         f"num_blocks={k}")
    rnn = prior.rnn
    hidden = rnn.belief_projection[0].out_features
    belief_dim, state_dim = rnn.belief_dim, rnn.state_projection[0].in_features
    for name, value in (("rnn_hidden_dim", belief_dim), ("hidden_dim", hidden),
                        ("num_categoricals", prior.num_categoricals)):
        if value % k:
            raise ValueError(f"{name}={value} does not split into num_blocks={k} blocks")
    post_layers = posterior.obs_rnn_to_post_projector
    if not any(type(m).__name__ == "_DreamerV3RMSNorm" for m in post_layers):
        raise ValueError("make_independent_blocks needs an RSSMPosteriorV3 built with use_rms_norm=True")

    # Every layer keeps the dependency structure at the level of blocks and is dense within it:
    # output group i of a layer reads input group j where reads[i, j]. With the identity, each block
    # is a model of its own.
    # GRU input projections: hidden group j is a function of the belief / categorical groups j reads.
    _mask_linear(rnn.belief_projection[0], _block_reads(hidden, belief_dim, reads))
    _mask_linear(rnn.state_projection[0], _block_reads(hidden, state_dim, reads))
    _group_norms(rnn.belief_projection, k)
    _group_norms(rnn.state_projection, k)
    # Block linear of block b reads [h_b, belief_proj, state_proj, action_proj]: keep the groups j of the
    # two latent projections that block b reads (the action projection is shared by every block).
    first = rnn.hidden_layers[0]
    mask = torch.ones_like(first.weight)
    block_belief = belief_dim // k
    groups = torch.cat([_group_of(hidden, k), _group_of(hidden, k)])
    for b in range(k):
        mask[b, block_belief:block_belief + 2 * hidden][~reads[b][groups]] = 0.0
    parametrize.register_parametrization(first, "weight", WeightMask(mask))
    _group_norms(rnn.hidden_layers, k)
    # Prior head h -> z.
    for layer in prior.rnn_to_prior_projector:
        if isinstance(layer, nn.Linear):
            _mask_linear(layer, _block_reads(layer.out_features, layer.in_features, reads))
    _group_norms(prior.rnn_to_prior_projector, k)
    # Posterior head [h, e] -> z: the first layer also reads all of the embedding.
    linears = [layer for layer in post_layers if isinstance(layer, nn.Linear)]
    embed = linears[0].in_features - belief_dim
    _mask_linear(linears[0], torch.cat([_block_reads(linears[0].out_features, belief_dim, reads),
                                        torch.ones(linears[0].out_features, embed)], 1))
    for layer in linears[1:]:
        _mask_linear(layer, _block_reads(layer.out_features, layer.in_features, reads))
    _group_norms(post_layers, k)
