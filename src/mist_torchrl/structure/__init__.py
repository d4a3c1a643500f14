"""Structure learning parts of MIST-WM (paper Section 3.1, Appendix D.1)."""

from mist_torchrl.structure.loss import MistDreamerV3Loss, MistStructureLoss, cosine_schedule
from mist_torchrl.structure.mask import MASK_GATE, MASKED_BELIEF, MASKED_STATE, GatedMask
from mist_torchrl.structure.mine import MINE, MINEStatistics, gaussian_mi
from mist_torchrl.structure.networks import (
    MaskedFeatures,
    MaskedFeaturesModule,
    MistStructure,
    masked_features_module,
)

__all__ = [
    "MASKED_BELIEF",
    "MASKED_STATE",
    "MASK_GATE",
    "MINE",
    "GatedMask",
    "MINEStatistics",
    "MaskedFeatures",
    "MaskedFeaturesModule",
    "MistDreamerV3Loss",
    "MistStructure",
    "MistStructureLoss",
    "cosine_schedule",
    "gaussian_mi",
    "masked_features_module",
]
