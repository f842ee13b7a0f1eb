"""PRQ / RSQ / RRQ: segments per reference protocol, functional form and torchmetrics class."""

from buol.metrics.functional import (
    PRQStats,
    _prq_compute,
    _prq_update,
    panoptic_reconstruction_quality,
)
from buol.metrics.protocol import PRQProtocol, prq_protocol
from buol.metrics.prq import PanopticReconstructionQuality
from buol.metrics.segments import Segments, build_segments

__all__ = [
    "PRQProtocol",
    "PRQStats",
    "PanopticReconstructionQuality",
    "Segments",
    "_prq_compute",
    "_prq_update",
    "build_segments",
    "panoptic_reconstruction_quality",
    "prq_protocol",
]
