"""Structure learning parts of MIST-WM (paper Section 3.1, Appendix D.1)."""

from mist_torchrl.structure.mine import MINE, MINEStatistics, gaussian_mi

__all__ = ["MINE", "MINEStatistics", "gaussian_mi"]
