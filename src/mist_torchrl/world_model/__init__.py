"""World models: DreamerV3 from TorchRL's modules and losses."""

from mist_torchrl.world_model.blocks import latent_blocks, make_independent_blocks
from mist_torchrl.world_model.dreamer import DreamerV3Parts, FirstObservationPosterior, make_dreamer_v3
from mist_torchrl.world_model.growth import Growth, earlier_mask_state, grow_latent, grown_spec

__all__ = ["DreamerV3Parts", "FirstObservationPosterior", "Growth", "earlier_mask_state", "grow_latent", "grown_spec",
           "latent_blocks", "make_dreamer_v3", "make_independent_blocks"]
