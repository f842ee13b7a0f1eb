"""buol: panoptic 3D scene reconstruction from a single image (BUOL, CVPR 2023, and baselines)."""

__version__ = "0.1.0"

from buol import precision as _precision  # noqa: E402,F401  (registers ${buol.precision:})
