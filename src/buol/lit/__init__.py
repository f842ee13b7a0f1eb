"""LightningModules of the two training stages."""

from buol.lit.stage2d import Stage2D
from buol.lit.stage3d import Stage3D

__all__ = ["Stage2D", "Stage3D"]
