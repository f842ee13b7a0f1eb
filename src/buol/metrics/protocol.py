"""Evaluation protocols of PRQ: the two reference evaluators as presets, departures as flags.

The presets reproduce Dahnert et al.'s evaluator (``xheon/panoptic-reconstruction``) and BUOL's
(``chtsy/buol``) rule for rule; see ``docs/prq.md`` for the rules and their sources.

| preset | segments | surface | resolution |
| --- | --- | --- | --- |
| ``dahnert`` (both) | thing ids ascending, then wall, floor (always) | df < 1 | 256^3 |
| ``buol``, ``front3d`` | every present panoptic id ascending | df < 1 | 256^3 |
| ``buol``, ``matterport`` | every present panoptic id ascending | df < 2 | 128^3 max-pool |

All presets thicken with the shifted +0..+2 box, match greedily at IoU > 0.25 and accumulate
per category over the dataset. Both reference category tables contain the ceiling on either
dataset (Dahnert's metric forces the Matterport table), so the presets default to
``buol.classes.MATTERPORT``; on 3D-Front the ceiling never has ground truth and therefore never
enters the averages.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from buol.classes import FLOOR, MATTERPORT, NUM_LOGITS, WALL, ClassTable

SegmentRule = Literal["dahnert", "buol"]
Thickening = Literal["shifted", "centred", "none"]
Matching = Literal["greedy", "optimal"]

# Offsets a of the thickening box: voxel u marks u + a for a in [lo, hi] per axis.
THICKENING_OFFSETS: dict[str, tuple[int, int]] = {
    "shifted": (0, 2),  # the reference: anchored at the voxel, grows towards +x, +y, +z
    "centred": (-1, 1),  # departure
    "none": (0, 0),  # departure
}


@dataclass(frozen=True)
class PRQProtocol:
    """All rules that decide a PRQ number.

    Attributes:
        segments: segment construction rule, ``"dahnert"`` or ``"buol"`` (``build_segments``).
        class_table: categories that may appear in the volumes; things and stuff.
        surface_threshold: a voxel belongs to a segment's mask when |df| < this (voxels).
        downsample: max-pool the masks to half resolution (kernel 3, stride 2, padding 1) and
            sample the frustum mask at even voxels (BUOL's Matterport evaluation).
        thickening: ``"shifted"`` (reference, +0..+2), ``"centred"`` (-1..+1) or ``"none"``.
        matching: ``"greedy"`` (reference: first unmatched same-class prediction in order with
            IoU > threshold) or ``"optimal"`` (maximum total IoU one-to-one, a departure).
        iou_threshold: a match needs IoU strictly greater than this.
    """

    segments: SegmentRule
    class_table: ClassTable
    surface_threshold: float
    downsample: bool = False
    thickening: Thickening = "shifted"
    matching: Matching = "greedy"
    iou_threshold: float = 0.25

    def __post_init__(self) -> None:
        _check_choice("segments", self.segments, ("dahnert", "buol"))
        _check_choice("thickening", self.thickening, tuple(THICKENING_OFFSETS))
        _check_choice("matching", self.matching, ("greedy", "optimal"))
        if not self.surface_threshold > 0:
            raise ValueError(f"surface_threshold must be > 0, got {self.surface_threshold}")
        if not 0 <= self.iou_threshold < 1:
            raise ValueError(f"iou_threshold must be in [0, 1), got {self.iou_threshold}")
        cats = self.class_table.categories
        if len(set(cats)) != len(cats) or not all(0 < c < NUM_LOGITS for c in cats):
            raise ValueError(f"class_table categories must be distinct ids in 1..12, got {cats}")
        if self.segments == "dahnert" and not {WALL, FLOOR} <= set(self.class_table.stuff):
            raise ValueError(
                "the dahnert segment rule always creates wall and floor segments, so "
                f"class_table.stuff must contain {WALL} and {FLOOR}, got {self.class_table.stuff}"
            )

    @property
    def window(self) -> tuple[int, int, int]:
        """(stride, lo, hi): output voxel v gathers input voxels u in [stride v + lo, stride v + hi]
        per axis. Pooling (kernel 3, stride 2, padding 1) followed by thickening with offsets [a, b]
        composes into one window of the full-resolution mask, per axis.
        """
        a, b = THICKENING_OFFSETS[self.thickening]
        stride, pool_lo, pool_hi = (2, -1, 1) if self.downsample else (1, 0, 0)
        return stride, pool_lo - stride * b, pool_hi - stride * a


def prq_protocol(
    protocol: SegmentRule = "dahnert",
    dataset: Literal["front3d", "matterport"] = "front3d",
    *,
    class_table: ClassTable | None = None,
    thickening: Thickening = "shifted",
    matching: Matching = "greedy",
) -> PRQProtocol:
    """The preset of a reference evaluator on a dataset, optionally with departures.

    Args:
        protocol: ``"dahnert"`` or ``"buol"``.
        dataset: ``"front3d"`` or ``"matterport"``.
        class_table: categories accepted in the volumes; default ``MATTERPORT`` (the tables of
            both reference evaluators). ``FRONT3D`` rejects ceiling labels instead.
        thickening: departure from the shifted thickening (``"centred"``, ``"none"``).
        matching: departure from greedy matching (``"optimal"``).

    Returns:
        The protocol.

    Raises:
        ValueError: unknown protocol or dataset.
    """
    _check_choice("protocol", protocol, ("dahnert", "buol"))
    _check_choice("dataset", dataset, ("front3d", "matterport"))
    buol_matterport = protocol == "buol" and dataset == "matterport"
    return PRQProtocol(
        segments=protocol,
        class_table=MATTERPORT if class_table is None else class_table,
        surface_threshold=2.0 if buol_matterport else 1.0,
        downsample=buol_matterport,
        thickening=thickening,
        matching=matching,
    )


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
