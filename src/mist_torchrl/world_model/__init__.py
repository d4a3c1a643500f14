"""World models: DreamerV3 from TorchRL's modules and losses."""

from mist_torchrl.world_model.dreamer import DreamerV3Parts, FirstObservationPosterior, make_dreamer_v3

__all__ = ["DreamerV3Parts", "FirstObservationPosterior", "make_dreamer_v3"]
