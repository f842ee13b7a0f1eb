"""2D training targets: the GT instance filter, panoptic 2D targets, multi-plane occupancy.

Pixel counts and lengths of the reference are given for a 320 x 240 image; they are rescaled
to the image they are applied to: areas by the pixel-area ratio, lengths (Gaussian sigma) by its
square root. Pixel coordinates are array indices (row, column), pixel centres on integers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from buol.classes import CEILING, FLOOR, NUM_LOGITS, WALL, is_in
from buol.geometry import FrustumGrid, lengths

REFERENCE_PIXELS = 320 * 240  # image area the reference's pixel thresholds refer to
THINGS = tuple(range(1, 10))
RULES = ("dahnert", "buol")


def area_scale(height: int, width: int) -> float:
    """Pixel-area ratio of an (height, width) image to the reference 320 x 240."""
    return height * width / REFERENCE_PIXELS


@dataclass(frozen=True)
class KeptInstances:
    """GT instances kept by ``filter_instances``.

    Attributes:
        ids: (K,) int64 raw instance ids, ascending; new id of ``ids[i]`` is i + 1.
        classes2d: (K,) int64 their 2D category (majority label or first-pixel label, per rule).
    """

    ids: np.ndarray
    classes2d: np.ndarray

    def subset(self, keep: np.ndarray) -> KeptInstances:
        return KeptInstances(self.ids[keep], self.classes2d[keep])


def filter_instances(
    semantic2d: np.ndarray,
    instance2d: np.ndarray,
    *,
    rule: str = "dahnert",
    min_pixels: float = 200,
    max_instances: int = 15,
    things: tuple[int, ...] = THINGS,
) -> KeptInstances:
    """Which 2D instances become GT instances (raw id 0 is never an instance).

    ``"dahnert"``: ids in ascending order; keep an id with more than ``min_pixels`` pixels whose
    majority 2D label (ties: smallest) is not void / wall / floor / ceiling, while fewer than
    ``max_instances`` were kept before it. ``"buol"``: every id whose first pixel (row-major)
    carries a thing label; no size or count limit.

    Args:
        semantic2d: (H, W) int category ids 0..12.
        instance2d: (H, W) int raw instance ids.
        rule: ``"dahnert"`` or ``"buol"``.
        min_pixels: Dahnert's size limit at 320 x 240, scaled by the pixel area to (H, W).
        max_instances: Dahnert's count limit.
        things: thing categories (used by the BUOL rule).
    """
    if rule not in RULES:
        raise ValueError(f"unknown instance rule {rule!r}; expected one of {RULES}")
    if semantic2d.shape != instance2d.shape or semantic2d.ndim != 2:
        raise ValueError(
            f"semantic2d {semantic2d.shape} and instance2d {instance2d.shape} must be equal (H, W)"
        )
    flat_sem = semantic2d.reshape(-1).astype(np.int64)
    ids, first, inverse, counts = np.unique(
        instance2d.reshape(-1), return_index=True, return_inverse=True, return_counts=True
    )
    if rule == "buol":
        classes = flat_sem[first]
        keep = (ids != 0) & np.isin(classes, things)
    else:
        votes = np.bincount(inverse * NUM_LOGITS + flat_sem, minlength=ids.size * NUM_LOGITS)
        classes = votes.reshape(ids.size, NUM_LOGITS).argmax(axis=1)  # argmax: ties -> smallest
        large = counts > min_pixels * area_scale(*semantic2d.shape)
        keep = (ids != 0) & large & ~np.isin(classes, (0, WALL, FLOOR, CEILING))
        keep &= np.cumsum(keep) <= max_instances  # ascending ids: the first max_instances win
    return KeptInstances(ids[keep].astype(np.int64), classes[keep].astype(np.int64))


def renumber(ids: np.ndarray, raw: torch.Tensor) -> torch.Tensor:
    """Raw instance ids -> 1..K by position in the ascending ``ids``; others 0 (same shape)."""
    out = torch.zeros_like(raw)
    if ids.size == 0:
        return out
    flat, where = raw.reshape(-1), torch.nonzero(raw.reshape(-1)).squeeze(1)
    values = flat[where]
    table = torch.from_numpy(ids)
    pos = torch.searchsorted(table, values).clamp_(max=len(ids) - 1)
    hit = table[pos] == values
    out.view(-1)[where[hit]] = pos[hit] + 1
    return out


def resize_nearest(array: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(..., H, W) -> (..., height, width) by nearest sampling of row floor(y H / height) (cv2
    INTER_NEAREST and torch ``nearest``); exact subsampling for integer factors."""
    big_h, big_w = array.shape[-2:]
    rows = torch.arange(height) * big_h // height
    cols = torch.arange(width) * big_w // width
    return array[..., rows[:, None], cols[None, :]]


def gaussian_heatmap(shape: tuple[int, ...], centers: torch.Tensor, sigma: float) -> torch.Tensor:
    """Max-combined Gaussians, peak 1 at each rounded center, cut to a (6 sigma + 3) window.

    Args:
        shape: grid shape (2D or 3D).
        centers: (K, D) float centers in array index coordinates.
        sigma: standard deviation in cells.

    Returns:
        ``shape`` float32 heatmap.
    """
    heat = torch.zeros(shape, dtype=torch.float32)
    radius = int(math.ceil(3 * sigma + 1))
    for center in torch.round(centers).long().tolist():
        lo = [max(c - radius, 0) for c in center]
        hi = [min(c + radius + 1, size) for c, size in zip(center, shape)]
        if any(a >= b for a, b in zip(lo, hi)):
            continue  # window entirely outside the grid
        blob = torch.ones((), dtype=torch.float32)
        for axis, (c, a, b) in enumerate(zip(center, lo, hi)):
            view = [1] * len(shape)
            view[axis] = -1
            coord = torch.arange(a, b, dtype=torch.float32) - c
            blob = blob * torch.exp(-(coord**2) / (2 * sigma**2)).view(view)  # separable
        region = heat[tuple(slice(a, b) for a, b in zip(lo, hi))]
        torch.maximum(region, blob, out=region)
    return heat


def instance_centers(instance: torch.Tensor, count: int) -> torch.Tensor:
    """(K, D) float64 mean index coordinates of ids 1..K of an int64 label grid (NaN if empty)."""
    flat = instance.reshape(-1)
    sel = torch.nonzero(flat).squeeze(1)
    labels = flat[sel] - 1
    size = torch.bincount(labels, minlength=count).double()
    coords, rest = [], sel
    for dim in reversed(instance.shape):
        coords.append(rest % dim)
        rest = rest // dim
    sums = [torch.bincount(labels, weights=c.double(), minlength=count) for c in reversed(coords)]
    return torch.stack(sums, dim=1) / size[:, None]


def panoptic_targets_2d(
    semantic: torch.Tensor,
    instance: torch.Tensor,
    raw_instance: torch.Tensor,
    centers: torch.Tensor,
    *,
    sigma: float,
    small_area: float,
    small_weight: float,
    void_center_weight: bool,
    things: tuple[int, ...] = THINGS,
) -> dict[str, torch.Tensor]:
    """Panoptic-DeepLab targets at the output resolution (h, w).

    Args:
        semantic: (h, w) int64 categories (already restricted to the dataset's classes).
        instance: (h, w) int64 kept instance ids 1..K (0 = none).
        raw_instance: (h, w) int64 raw 2D segment ids (any segment, things and stuff).
        centers: (K, 2) float64 (row, col) mask means of the kept instances at (h, w).
        sigma: center Gaussian sigma, pixels at (h, w).
        small_area: thing segments with fewer pixels than this at (h, w) get ``small_weight``.
        small_weight: CE weight of those pixels (1 disables the weighting).
        void_center_weight: center weight also on class-0 segment pixels (3D-Front: yes).
        things: thing categories.

    Returns:
        ``semantic_weight2d`` (h, w), ``center2d`` (1, h, w), ``center_weight2d`` (h, w),
        ``offset2d`` (2, h, w) (dy, dx) pixels, ``offset_weight2d`` (h, w); all float32.
    """
    h, w = semantic.shape
    _, inverse, counts = torch.unique(raw_instance, return_inverse=True, return_counts=True)
    thing = is_in(semantic, things)
    small = (counts[inverse] < small_area) & thing & (raw_instance != 0)
    weight = torch.where(small, small_weight, 1.0).float()
    labelled = raw_instance != 0
    if not void_center_weight:
        labelled &= semantic != 0
    offset = torch.zeros(2, h, w, dtype=torch.float32)
    member = instance > 0
    if centers.shape[0]:
        rows, cols = torch.nonzero(member, as_tuple=True)
        target = centers[instance[rows, cols] - 1]
        offset[0, rows, cols] = (target[:, 0] - rows).float()
        offset[1, rows, cols] = (target[:, 1] - cols).float()
    return {
        "semantic_weight2d": weight,
        "center2d": gaussian_heatmap((h, w), centers, sigma)[None],
        "center_weight2d": labelled.float(),
        "offset2d": offset,
        "offset_weight2d": member.float(),
    }


def dilate(volume: torch.Tensor, size: int | tuple[int, int, int]) -> torch.Tensor:
    """(D, H, W) bool dilation with an odd box (cells outside the volume are empty).

    ``size``: one odd edge for a cube, or three odd edges (D, H, W). Separable: per axis,
    (edge - 1) / 2 one-cell shifts OR-ed in; bool ops beat max_pool3d.
    """
    sizes = (size,) * 3 if isinstance(size, int) else tuple(size)
    if len(sizes) != 3 or any(e < 1 or e % 2 != 1 for e in sizes):
        raise ValueError(f"dilation size must be odd and positive (one or three), got {size}")
    out = volume.clone()
    for axis, edge in enumerate(sizes):
        for _ in range(edge // 2):
            grown = out.clone()
            n = out.shape[axis]
            grown.narrow(axis, 1, n - 1).logical_or_(out.narrow(axis, 0, n - 1))
            grown.narrow(axis, 0, n - 1).logical_or_(out.narrow(axis, 1, n - 1))
            out = grown
    return out


def multiplane_occupancy(
    occupied: torch.Tensor,
    frustum: torch.Tensor,
    depth: torch.Tensor,
    grid: FrustumGrid,
    *,
    margin: float = 0.6,
    dilation: int = 1,
    mask_dilation: int = 2,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Multi-plane occupancy target and its loss mask (BUOL's ``gen_occ2d_tg``).

    Cell [plane, v, u] is 1 when any frustum voxel with a valid projection onto pixel (u, v) in
    that depth plane is occupied (the reference writes voxel by voxel and keeps the last write;
    the maximum is its deterministic version), then dilated by ``dilation`` planes in depth and
    1 pixel in the image (the reference's 3 x 3 x 3 at 6 cm planes). The loss mask holds the
    planes strictly behind the GT depth plane of valid-depth pixels and in front of
    (deepest GT depth plane in the image + ``margin``), dilated by ``mask_dilation`` planes and
    2 pixels (the reference's 5 x 5 x 5). The pixel radii are those of the reference's lifting
    image; they are image lengths, not metres, and are not rescaled.

    Args:
        occupied: (G, G, G) bool, GT distance < truncation.
        frustum: (G, G, G) bool voxels allowed to contribute.
        depth: (h, w) float32 GT depth at the grid's image size, metres (0 = invalid).
        grid: the frustum grid (intrinsics at (h, w), M = ``grid.num_planes``).
        margin: metres behind the deepest depth plane (reference: 10 planes of 6 cm),
            converted with ``buol.geometry.lengths.planes``.
        dilation, mask_dilation: depth radii in planes (reference 1 and 2 at 6 cm planes;
            the configs convert 0.06 m and 0.12 m).

    Returns:
        (M, h, w) float32 target and (M, h, w) float32 loss mask.
    """
    m, (h, w) = grid.num_planes, depth.shape
    proj = grid.projection
    hit = (occupied.reshape(-1) & frustum.reshape(-1))[proj.voxel]
    cells = torch.zeros(m * h * w, dtype=torch.bool)
    cells[proj.plane[hit] * (h * w) + proj.pixel[hit]] = True
    target = dilate(cells.view(m, h, w), (2 * dilation + 1, 3, 3)).float()

    valid = depth > 0
    planes = torch.arange(m).view(m, 1, 1)
    mask = torch.zeros(m, h, w, dtype=torch.bool)
    if valid.any():
        surface = grid.plane_index(depth)
        limit = int(surface[valid].max()) + lengths.planes(margin, m, grid.plane_depth,
                                                           minimum=0)
        mask = dilate((planes > surface) & (planes < limit) & valid, (2 * mask_dilation + 1, 5, 5))
    return target, mask.float()
