"""Panoptic merge of the 3D grouping, and the chain from 3D model outputs to a panoptic volume.

The merge handles stuff, the minimum segment size and the hole filling; the module docstring
of ``buol.models.grouping3d`` describes the whole chain.
"""

from __future__ import annotations

from typing import Literal

import torch

from buol.classes import FRONT3D, LABEL_DIVISOR
from buol.geometry import FrustumGrid
from buol.models.grouping3d import (
    Fallback,
    extract_surface,
    group_by_2d_centers,
    group_by_3d_centers,
    group_by_channels,
)

Grouping = Literal["centers2d", "centers3d", "channels"]


def fill_order(radius: int) -> torch.Tensor:
    """(n^3, 3) int64 neighbour offsets in the official scan order.

    Each axis runs over -radius .. radius - 1 (the official, asymmetric range) sorted by |offset|
    (0, -1, 1, -2, 2, -3 for radius 3), nested x, then y, then z; not Euclidean order.
    """
    axis = torch.arange(-radius, radius)
    axis = axis[axis.abs().argsort(stable=True)]
    return torch.cartesian_prod(axis, axis, axis)


def fill_holes(panoptic: torch.Tensor, holes: torch.Tensor, *, radius: int = 3) -> torch.Tensor:
    """Holes take the first non-zero label met in ``fill_order(radius)`` (labels before filling).

    Args:
        panoptic: (G, G, G) int64 labels, 0 = unlabelled.
        holes: (G, G, G) bool voxels to fill (where ``panoptic`` is 0).
        radius: search radius, voxels.

    Returns:
        (G, G, G) int64 filled copy; holes without a labelled neighbour stay 0. Neighbours
        outside the grid count as unlabelled.
    """
    g = torch.tensor(panoptic.shape, device=panoptic.device)
    points = holes.nonzero()  # (H, 3)
    label = torch.zeros(len(points), dtype=panoptic.dtype, device=panoptic.device)
    for offset in fill_order(radius).to(panoptic.device):  # a loop over 216 offsets
        open_ = (label == 0).nonzero().squeeze(1)
        if not len(open_):
            break
        where = points[open_] + offset
        inside = ((where >= 0) & (where < g)).all(1)
        where = where.clamp(min=torch.zeros_like(g), max=g - 1)
        found = panoptic[where[:, 0], where[:, 1], where[:, 2]] * inside
        label[open_] = found
    filled = panoptic.clone()
    filled[holes] = label
    return filled


def merge_panoptic(
    semantic: torch.Tensor,
    instance: torch.Tensor,
    *,
    surface: torch.Tensor | None = None,
    things: tuple[int, ...] = FRONT3D.things,
    min_segment_voxels: int = 100,
    fill_radius: int | None = 3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stuff segments, segment-size filter, hole filling and consecutive thing ids.

    Every labelled non-thing category is one stuff segment (instance 0); a thing voxel without
    an instance is unlabelled. Segments (things per instance, stuff per category) with fewer
    than ``min_segment_voxels`` voxels are removed (100 at 3 cm, ``scaled_min_segment_voxels``
    for other voxel sizes). Then, if ``surface`` and ``fill_radius`` are given, unlabelled
    surface voxels are filled (``fill_holes``), as in the official code.

    Args:
        semantic: (G, G, G) int64 categories after grouping.
        instance: (G, G, G) int64 instance ids of the thing voxels (any positive ids).
        surface: (G, G, G) bool surface mask of ``extract_surface``.

    Returns:
        semantic (G, G, G) int64 and instance (G, G, G) int64, things 1..N, stuff and free 0.
    """
    if semantic.shape != instance.shape or semantic.dim() != 3:
        raise ValueError(f"semantic {tuple(semantic.shape)} and instance {tuple(instance.shape)} "
                         "must be equal (G, G, G) volumes")
    if instance.numel() and int(instance.max()) >= LABEL_DIVISOR:
        raise ValueError(f"instance ids must stay below {LABEL_DIVISOR}")
    # Labelled voxels are sparse (surface only): every step below works on their indices.
    index = semantic.reshape(-1).nonzero().squeeze(1)
    labels, ids = semantic.reshape(-1)[index], instance.reshape(-1)[index]
    is_thing = torch.isin(labels, torch.tensor(things, device=labels.device))
    keep = ~is_thing | (ids > 0)
    index, segment = index[keep], (labels * LABEL_DIVISOR + ids * is_thing)[keep]
    _, inverse, counts = segment.unique(return_inverse=True, return_counts=True)
    large = (counts >= min_segment_voxels)[inverse]
    panoptic = torch.zeros_like(semantic)
    panoptic.view(-1)[index[large]] = segment[large]
    if surface is not None and fill_radius:
        panoptic = fill_holes(panoptic, surface & (panoptic == 0), radius=fill_radius)
    index = panoptic.view(-1).nonzero().squeeze(1)
    segment = panoptic.view(-1)[index]
    ids = segment % LABEL_DIVISOR
    semantic, instance = torch.zeros_like(panoptic), torch.zeros_like(panoptic)
    semantic.view(-1)[index] = segment // LABEL_DIVISOR
    things_at = ids > 0
    instance.view(-1)[index[things_at]] = segment[things_at].unique(return_inverse=True)[1] + 1
    return semantic, instance


def panoptic_from_outputs(
    outputs: dict[str, torch.Tensor],
    *,
    grouping: Grouping,
    grid: FrustumGrid | None = None,
    centers: torch.Tensor | None = None,
    center_classes: torch.Tensor | None = None,
    things: tuple[int, ...] = FRONT3D.things,
    surface_threshold: float = 1.5,
    min_segment_voxels: int = 100,
    fill_radius: int | None = 3,
    fallback: Fallback = "drop",
) -> dict[str, torch.Tensor]:
    """The panoptic volume of one frame from the 3D model's outputs.

    Args:
        outputs: one frame of the 3D model's dict (no batch dim or batch 1): ``occupancy3d``
            (1, G, G, G), ``geometry`` (1, G, G, G), ``semantic3d`` (C, G, G, G), and per
            grouping ``offset3d`` (3, G, G, G) (centers2d: pixels; centers3d: voxels) plus
            ``center3d`` (centers3d) or ``instance3d`` (channels).
        grouping: ``"centers2d"`` (BU, BUOL), ``"centers3d"`` (BU-3D), ``"channels"`` (TD-PD).
        grid, centers, center_classes: for ``"centers2d"``: the frame's grid and the 2D
            centers (K, 2) (y, x) with their classes (K,) (``buol.models.grouping2d``).
        things, surface_threshold, min_segment_voxels, fill_radius, fallback: see
            ``extract_surface``, ``merge_panoptic`` and ``group_by_2d_centers``.

    Returns:
        ``semantic`` (G, G, G) int64, ``instance`` (G, G, G) int64, ``geometry`` (G, G, G)
        float32 occupancy-gated TDF.
    """
    def get(key: str) -> torch.Tensor:
        if key not in outputs:
            raise KeyError(f"grouping {grouping!r} needs outputs[{key!r}]")
        value = outputs[key]
        return value[0] if value.dim() == 5 and value.shape[0] == 1 else value

    semantic, surface, geometry = extract_surface(
        get("occupancy3d"), get("geometry"), get("semantic3d"), surface_threshold=surface_threshold)
    if grouping == "centers2d":
        if grid is None or centers is None or center_classes is None:
            raise ValueError("grouping 'centers2d' needs grid, centers and center_classes")
        semantic, instance = group_by_2d_centers(semantic, get("offset3d"), centers,
                                                 center_classes, grid=grid, things=things,
                                                 fallback=fallback)
    elif grouping == "centers3d":
        semantic, instance = group_by_3d_centers(semantic, get("center3d"), get("offset3d"),
                                                 things=things, fallback=fallback)
    elif grouping == "channels":
        semantic, instance = group_by_channels(semantic, get("instance3d"), things=things)
    else:
        raise ValueError(f"grouping must be centers2d, centers3d or channels, got {grouping!r}")
    semantic, instance = merge_panoptic(semantic, instance, surface=surface, things=things,
                                        min_segment_voxels=min_segment_voxels,
                                        fill_radius=fill_radius)
    return {"semantic": semantic, "instance": instance, "geometry": geometry}
