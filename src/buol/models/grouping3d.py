"""3D grouping: from the 3D model's outputs to a panoptic volume, one frame at a time.

Steps (official BUOL post-processing, reference §10; ``panoptic_from_outputs`` chains them):

1. ``extract_surface``: the TDF is set to the truncation where the occupancy logit is <= 0; the
   surface is |TDF| < ``surface_threshold``; semantics = argmax there, 0 elsewhere.
2. Instances of the thing voxels, by one of
   ``group_by_2d_centers`` (BU, BUOL; paper eq. 5), ``group_by_3d_centers`` (BU-3D) or
   ``group_by_channels`` (TD-PD).
3. ``merge_panoptic``: one segment per stuff class (every labelled non-thing class, instance 0),
   segments under ``min_segment_voxels`` dropped, then surface voxels left at 0 take the first
   labelled neighbour in the official scan order (radius 3), and thing ids become 1..N.

Outputs follow the metric's convention: ``semantic`` (G, G, G) int64, ``instance`` (G, G, G)
int64 with things 1..N and stuff 0.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

from buol.classes import FRONT3D
from buol.geometry import FrustumGrid

Fallback = Literal["drop", "single_instance"]


def scaled_min_segment_voxels(voxel_size: float, *, reference_voxels: int = 100,
                              reference_voxel_size: float = 0.03) -> int:
    """The official 100-voxel minimum segment at 3 cm, scaled by voxel volume (64^3: 2)."""
    return max(1, round(reference_voxels * (reference_voxel_size / voxel_size) ** 3))


def extract_surface(
    occupancy: torch.Tensor,
    geometry: torch.Tensor,
    semantic: torch.Tensor,
    *,
    surface_threshold: float = 1.5,
    truncation: float = 3.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Occupancy-gated surface and its semantics.

    Args:
        occupancy: (G, G, G) or (1, G, G, G) float occupancy logits.
        geometry: (G, G, G) or (1, G, G, G) float TDF, voxels.
        semantic: (C, G, G, G) float semantic logits.
        surface_threshold: |TDF| below this is surface (1.5 at 256^3; the official code uses
            2.0 for Matterport).
        truncation: value written where the occupancy logit is <= 0, voxels.

    Returns:
        semantic (G, G, G) int64 (argmax on the surface, 0 elsewhere), surface (G, G, G) bool,
        gated geometry (G, G, G) float32.
    """
    occupancy, geometry = _volume("occupancy", occupancy), _volume("geometry", geometry)
    if semantic.dim() != 4 or semantic.shape[1:] != geometry.shape:
        raise ValueError(f"semantic logits must be (C, *{tuple(geometry.shape)}), got "
                         f"{tuple(semantic.shape)}")
    if occupancy.shape != geometry.shape:
        raise ValueError(f"occupancy {tuple(occupancy.shape)} and geometry "
                         f"{tuple(geometry.shape)} differ in shape")
    gated = torch.where(occupancy > 0, geometry.float(), truncation)
    surface = gated.abs() < surface_threshold
    # The surface is sparse: an argmax over its voxels only avoids a slow strided reduction
    # over all G^3 (6.7 s -> ~0.1 s at 256^3 on one core).
    index = surface.view(-1).nonzero().squeeze(1)
    labels = torch.zeros(surface.shape, dtype=torch.int64, device=surface.device)
    labels.view(-1)[index] = semantic.reshape(semantic.shape[0], -1)[:, index].argmax(0)
    return labels, surface, gated


def _volume(name: str, value: torch.Tensor) -> torch.Tensor:
    if value.dim() == 4 and value.shape[0] == 1:
        value = value[0]
    if value.dim() != 3:
        raise ValueError(f"{name} must be (G, G, G) or (1, G, G, G), got {tuple(value.shape)}")
    return value


def _thing_voxels(semantic: torch.Tensor, things: tuple[int, ...]) -> torch.Tensor:
    """(M,) int64 flat indices of the voxels labelled with a thing class."""
    if semantic.dim() != 3 or semantic.dtype != torch.int64:
        raise ValueError(f"semantic must be a (G, G, G) int64 volume, got "
                         f"{tuple(semantic.shape)} {semantic.dtype}")
    labelled = semantic.reshape(-1).nonzero().squeeze(1)  # sparse: isin on labelled voxels only
    is_thing = torch.isin(semantic.reshape(-1)[labelled], torch.tensor(things,
                                                                      device=semantic.device))
    return labelled[is_thing]


def _nearest(points: torch.Tensor, centers: torch.Tensor, chunk: int = 1 << 16) -> torch.Tensor:
    """(M, D) points, (K, D) centers -> (M,) int64 index of the nearest center (L2)."""
    points, centers = points.double(), centers.double()
    return torch.cat([torch.cdist(p, centers).argmin(1) for p in points.split(chunk)]) if len(
        points) else torch.zeros(0, dtype=torch.int64, device=points.device)


def _offsets(name: str, value: torch.Tensor, channels: int, shape: torch.Size) -> torch.Tensor:
    if value.dim() != 4 or value.shape[0] < channels or value.shape[1:] != shape:
        raise ValueError(f"{name} must be ({channels}+, *{tuple(shape)}), got "
                         f"{tuple(value.shape)}")
    return value.reshape(value.shape[0], -1)


def group_by_2d_centers(
    semantic: torch.Tensor,
    offset3d: torch.Tensor,
    centers: torch.Tensor,
    center_classes: torch.Tensor,
    *,
    grid: FrustumGrid,
    things: tuple[int, ...] = FRONT3D.things,
    fallback: Fallback = "drop",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each thing voxel takes the nearest 2D center of its own category (paper eq. 5).

    A voxel projects to the pixel (row v, column u) of the lifting image (``grid``), floor of
    the continuous projection as in ``FrustumGrid.projection`` and the ``offset3d`` targets of
    ``buol.data.targets3d``; its predicted center is (v + dv, u + du). A category without any
    2D center: with ``fallback="drop"`` (official) its voxels become semantic 0 (then left to
    the hole filling of ``merge_panoptic``); with ``"single_instance"`` they form one instance.

    Args:
        semantic: (G, G, G) int64 surface semantics (``extract_surface``).
        offset3d: (3, G, G, G) float; channels 0, 1 = dv, du in pixels at the lifting
            resolution (channel 2, the depth offset, is unused as in the official code).
        centers: (K, 2) float (y, x) 2D centers in pixels at the lifting resolution.
        center_classes: (K,) int64 category of each center.
        grid: the frame's frustum grid (its intrinsics give the projection).
        things: thing categories.
        fallback: ``"drop"`` or ``"single_instance"``.

    Returns:
        semantic (G, G, G) int64 (a copy, dropped voxels set to 0) and instance (G, G, G) int64:
        center index + 1, K + category for fallback instances, 0 elsewhere.
    """
    if centers.dim() != 2 or centers.shape[1] != 2 or center_classes.shape != centers.shape[:1]:
        raise ValueError(f"centers must be (K, 2) with center_classes (K,), got "
                         f"{tuple(centers.shape)} and {tuple(center_classes.shape)}")
    if tuple(semantic.shape) != grid.shape:
        raise ValueError(f"semantic {tuple(semantic.shape)} does not match the grid {grid.shape}")
    index = _thing_voxels(semantic, things)
    offset = _offsets("offset3d", offset3d, 2, semantic.shape)[:2, index].double()
    uv, _ = grid.camera_to_pixel(grid.voxel_to_camera(grid.voxel_coordinates(index.cpu())))
    uv = uv.floor().to(offset.device)
    predicted = torch.stack((uv[:, 1] + offset[0], uv[:, 0] + offset[1]), 1)  # (M, 2) yx
    return _assign(semantic, index, predicted, centers, center_classes, fallback)


def _assign(semantic, index, predicted, centers, center_classes, fallback):
    """Nearest center of the voxel's own category (class-aware grouping)."""
    if fallback not in ("drop", "single_instance"):
        raise ValueError(f"fallback must be 'drop' or 'single_instance', got {fallback!r}")
    semantic = semantic.clone()
    flat, instance = semantic.view(-1), torch.zeros_like(semantic)
    labels = flat[index]
    centers, center_classes = centers.to(predicted), center_classes.to(index.device)
    for category in labels.unique().tolist():  # a loop over categories, not voxels
        chosen = labels == category
        candidates = (center_classes == category).nonzero().squeeze(1)
        if len(candidates):
            ids = candidates[_nearest(predicted[chosen], centers[candidates])] + 1
        elif fallback == "drop":
            flat[index[chosen]] = 0
            continue
        else:
            ids = torch.full((int(chosen.sum()),), len(centers) + category, device=index.device)
        instance.view(-1)[index[chosen]] = ids
    return semantic, instance


def find_centers_3d(
    center3d: torch.Tensor, *, threshold: float = 0.1, nms_kernel: int = 7, top_k: int = 200
) -> torch.Tensor:
    """Peaks of the 3D center heatmap (BU-3D).

    The constants are Panoptic-DeepLab's 2D ones reused in 3D; the paper gives none, so this is
    an assumption. A peak is a voxel above ``threshold`` equal to the maximum of its
    ``nms_kernel``^3 neighbourhood; the ``top_k`` highest are kept.

    Args:
        center3d: (G, G, G) or (1, G, G, G) float center heatmap.

    Returns:
        (K, 3) int64 voxel coordinates (i, j, k), highest score first.
    """
    heat = _volume("center3d", center3d).float()
    pooled = heat[None, None]
    pad = nms_kernel // 2
    # A box max is separable; three 1D passes cost 3 * k instead of k^3 reads per voxel.
    for kernel in ((nms_kernel, 1, 1), (1, nms_kernel, 1), (1, 1, nms_kernel)):
        padding = tuple(pad if k > 1 else 0 for k in kernel)
        pooled = F.max_pool3d(pooled, kernel, stride=1, padding=padding)
    peaks = ((heat == pooled[0, 0]) & (heat > threshold)).reshape(-1).nonzero().squeeze(1)
    scores = heat.reshape(-1)[peaks]
    order = scores.argsort(descending=True, stable=True)[:top_k]
    g = heat.shape
    flat = peaks[order]
    return torch.stack((flat // (g[1] * g[2]), (flat // g[2]) % g[1], flat % g[2]), 1)


def _majority_class(semantic: torch.Tensor, instance: torch.Tensor, index: torch.Tensor) -> None:
    """In place: every instance's voxels take its most frequent category (ties: smaller id)."""
    ids, labels = instance.view(-1)[index], semantic.view(-1)[index]
    if not len(ids):
        return
    classes = int(labels.max()) + 1
    votes = torch.bincount(ids * classes + labels, minlength=(int(ids.max()) + 1) * classes)
    winner = votes.view(-1, classes).argmax(1)
    semantic.view(-1)[index] = winner[ids]


def group_by_3d_centers(
    semantic: torch.Tensor,
    center3d: torch.Tensor,
    offset3d_voxel: torch.Tensor,
    *,
    things: tuple[int, ...] = FRONT3D.things,
    threshold: float = 0.1,
    nms_kernel: int = 7,
    top_k: int = 200,
    fallback: Fallback = "drop",
) -> tuple[torch.Tensor, torch.Tensor]:
    """BU-3D: each thing voxel at (i, j, k) + offset goes to the nearest 3D center.

    Class-agnostic like Panoptic-DeepLab: the instance's category is the majority semantic of
    its voxels. Without any center, the thing voxels are handled as ``group_by_2d_centers``
    handles a category without centers (``fallback``).

    Args:
        semantic: (G, G, G) int64 surface semantics.
        center3d: (G, G, G) or (1, G, G, G) float center heatmap.
        offset3d_voxel: (3, G, G, G) float (di, dj, dk) to the instance's 3D center, voxels.
        things, threshold, nms_kernel, top_k: see ``find_centers_3d``.

    Returns:
        semantic (G, G, G) int64 (majority-voted copy) and instance (G, G, G) int64.
    """
    index = _thing_voxels(semantic, things)
    offset = _offsets("offset3d_voxel", offset3d_voxel, 3, semantic.shape)[:3, index]
    centers = find_centers_3d(center3d, threshold=threshold, nms_kernel=nms_kernel, top_k=top_k)
    g = semantic.shape
    ijk = torch.stack((index // (g[1] * g[2]), (index // g[2]) % g[1], index % g[2]), 1)
    predicted = ijk.double() + offset.t().double()
    if not len(centers):
        no_center = torch.zeros(0, dtype=torch.int64)
        return _assign(semantic, index, predicted, centers.double(), no_center, fallback)
    semantic = semantic.clone()
    instance = torch.zeros_like(semantic)
    instance.view(-1)[index] = _nearest(predicted, centers) + 1
    _majority_class(semantic, instance, index)
    return semantic, instance


def group_by_channels(
    semantic: torch.Tensor,
    instance_logits: torch.Tensor,
    *,
    things: tuple[int, ...] = FRONT3D.things,
) -> tuple[torch.Tensor, torch.Tensor]:
    """TD-PD: a thing voxel's instance is its argmax over the instance channels 1..K.

    Channel 0 ("no instance") is left out of the argmax: the voxel is already a thing by its
    semantics. The instance's category is the majority semantic of its voxels.

    Args:
        semantic: (G, G, G) int64 surface semantics.
        instance_logits: (K + 1, G, G, G) float channel logits.

    Returns:
        semantic (G, G, G) int64 (majority-voted copy) and instance (G, G, G) int64 channel.
    """
    index = _thing_voxels(semantic, things)
    logits = _offsets("instance_logits", instance_logits, 2, semantic.shape)
    semantic, instance = semantic.clone(), torch.zeros_like(semantic)
    instance.view(-1)[index] = logits[1:, index].argmax(0) + 1
    _majority_class(semantic, instance, index)
    return semantic, instance
