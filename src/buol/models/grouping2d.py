"""Panoptic-DeepLab 2D post-processing: center NMS, pixel grouping, thing classes by vote.

One frame at a time, at the lifting resolution (h, w). ``panoptic2d`` returns the instance
centers that received a thing class; they feed BUOL's 3D grouping, and their masks are what the
TD-PD baseline lifts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class Panoptic2D:
    """2D panoptic result of one frame.

    Attributes:
        instance: (h, w) int64, thing instance id 1..K, 0 elsewhere.
        centers: (K, 2) float32 (y, x) pixel of instance id i + 1 at row i.
        classes: (K,) int64 thing category of instance id i + 1 at row i.
        semantic: (h, w) int64 category per pixel: the instance's class on thing pixels, the
            argmax on stuff segments of at least ``stuff_area`` pixels, 0 (void) elsewhere.
    """

    instance: Tensor
    centers: Tensor
    classes: Tensor
    semantic: Tensor


def _check_map(name: str, x: Tensor, channels: int | None) -> None:
    if x.dim() != 3 or (channels is not None and x.shape[0] != channels):
        c = "C" if channels is None else channels
        raise ValueError(f"{name}: expected shape ({c}, h, w), got {tuple(x.shape)}")


def find_instance_centers(
    center2d: Tensor, *, threshold: float = 0.1, nms_kernel: int = 7, top_k: int = 200
) -> Tensor:
    """Peaks of the center heatmap: above ``threshold`` and the maximum of their NMS window.

    Args:
        center2d: (1, h, w) float center heatmap.
        threshold: minimum score (strictly greater) of a center.
        nms_kernel: odd side of the max-pool window, pixels.
        top_k: keep at most this many centers, the highest scores (ties: raster order).

    Returns:
        (K, 2) int64 (y, x) pixels in raster order, K <= top_k.
    """
    _check_map("center2d", center2d, 1)
    if nms_kernel < 1 or nms_kernel % 2 == 0:
        raise ValueError(f"nms_kernel must be a positive odd integer, got {nms_kernel}")
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    heat = center2d[0].detach()
    pooled = F.max_pool2d(heat[None, None], nms_kernel, stride=1, padding=nms_kernel // 2)[0, 0]
    flat = torch.nonzero(((heat > threshold) & (heat == pooled)).flatten()).squeeze(1)
    if flat.numel() > top_k:
        # Stable sort: among equal scores the earlier raster position wins.
        order = torch.sort(heat.flatten()[flat], descending=True, stable=True).indices
        flat = torch.sort(flat[order[:top_k]]).values
    width = heat.shape[1]
    return torch.stack([flat // width, flat % width], dim=1)


def group_pixels(centers: Tensor, offset2d: Tensor, mask: Tensor) -> Tensor:
    """Assign every masked pixel to the center nearest to (pixel + offset).

    Args:
        centers: (K, 2) (y, x) pixels, int or float.
        offset2d: (2, h, w) float (dy, dx) from a pixel to its instance center, pixels.
        mask: (h, w) bool pixels to group (the predicted things).

    Returns:
        (h, w) int64: 1 + index of the nearest center on masked pixels, 0 elsewhere (and
        everywhere when K = 0). Distance ties go to the lower index.
    """
    _check_map("offset2d", offset2d, 2)
    h, w = offset2d.shape[1:]
    if tuple(mask.shape) != (h, w) or mask.dtype != torch.bool:
        raise ValueError(f"mask: expected bool ({h}, {w}), got {mask.dtype} {tuple(mask.shape)}")
    if centers.dim() != 2 or centers.shape[1] != 2:
        raise ValueError(f"centers: expected shape (K, 2), got {tuple(centers.shape)}")
    instance = torch.zeros(h, w, dtype=torch.int64, device=offset2d.device)
    if centers.shape[0] == 0 or not mask.any():
        return instance
    yx = torch.nonzero(mask)  # (N, 2)
    target = yx.to(offset2d.dtype) + offset2d.detach()[:, yx[:, 0], yx[:, 1]].T  # (N, 2)
    distance = torch.cdist(target, centers.to(target), compute_mode="donot_use_mm_for_euclid_dist")
    instance[yx[:, 0], yx[:, 1]] = distance.argmin(dim=1) + 1
    return instance


def panoptic2d(
    semantic_logits: Tensor,
    center2d: Tensor,
    offset2d: Tensor,
    *,
    thing_ids: Sequence[int],
    stuff_area: int = 64,
    threshold: float = 0.1,
    nms_kernel: int = 7,
    top_k: int = 200,
) -> Panoptic2D:
    """Panoptic-DeepLab merge of semantics and instances for one frame.

    Thing pixels (argmax in ``thing_ids``) are grouped to the nearest center; each instance takes
    the majority semantic class of its pixels (ties: the lower id). Centers that no thing pixel
    chose are dropped and the rest renumbered 1..K in center order.

    Args:
        semantic_logits: (C, h, w) float semantic logits (or probabilities).
        center2d: (1, h, w) float center heatmap.
        offset2d: (2, h, w) float (dy, dx) offsets, pixels.
        thing_ids: thing category ids.
        stuff_area: minimum pixels of a kept stuff segment.
        threshold, nms_kernel, top_k: center detection (``find_instance_centers``).

    Returns:
        ``Panoptic2D`` with K kept instances.
    """
    _check_map("semantic_logits", semantic_logits, None)
    num_classes, h, w = semantic_logits.shape
    for name, x in (("center2d", center2d), ("offset2d", offset2d)):
        if tuple(x.shape[1:]) != (h, w):
            raise ValueError(f"{name}: expected spatial size {(h, w)}, got {tuple(x.shape)}")
    things = torch.as_tensor(list(thing_ids), dtype=torch.int64, device=semantic_logits.device)
    if ((things < 0) | (things >= num_classes)).any():
        raise ValueError(f"thing_ids {list(thing_ids)} outside [0, {num_classes})")
    semantic = semantic_logits.detach().argmax(dim=0)
    thing_mask = torch.isin(semantic, things)
    centers = find_instance_centers(
        center2d, threshold=threshold, nms_kernel=nms_kernel, top_k=top_k
    )
    instance = group_pixels(centers, offset2d, thing_mask)
    # votes[i, c]: pixels of instance i (0 = none) predicted as class c.
    votes = torch.bincount(
        instance.flatten() * num_classes + semantic.flatten(),
        minlength=(centers.shape[0] + 1) * num_classes,
    )
    votes = votes.view(-1, num_classes)[1:]
    kept = votes.sum(dim=1) > 0
    classes = votes.argmax(dim=1)[kept]
    relabel = torch.zeros(centers.shape[0] + 1, dtype=torch.int64, device=instance.device)
    relabel[1:][kept] = torch.arange(1, int(kept.sum()) + 1, device=instance.device)
    instance = relabel[instance]
    out_semantic = _stuff_semantic(semantic, thing_mask, stuff_area)
    labelled = instance > 0
    out_semantic[labelled] = classes[instance[labelled] - 1]
    return Panoptic2D(instance, centers[kept].to(torch.float32), classes, out_semantic)


def _stuff_semantic(semantic: Tensor, thing_mask: Tensor, stuff_area: int) -> Tensor:
    """(h, w) argmax on stuff classes whose area (pixels, per frame) is >= stuff_area, else 0."""
    stuff = torch.where(thing_mask, 0, semantic)
    area = torch.bincount(stuff.flatten())
    small = area < stuff_area
    small[0] = True  # class 0 is void either way
    return torch.where(small[stuff], 0, stuff)
