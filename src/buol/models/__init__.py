"""Plain nn.Modules and pure functions of the BUOL pipeline.

Functions stay in their modules (``buol.models.grouping2d.panoptic2d``): the package attribute
``panoptic2d`` is the decoder module of that name.
"""

from buol.models.backbone2d import ResNetBackbone
from buol.models.grouping2d import Panoptic2D
from buol.models.losses2d import Loss2D
from buol.models.model2d import PAPER_KWARGS, Model2D

__all__ = [
    "PAPER_KWARGS",
    "Loss2D",
    "Model2D",
    "Panoptic2D",
    "ResNetBackbone",
]
