"""TD-PD instance channels: which 2D instance goes to which lifted channel, and 3D targets.

TD-PD (Dahnert et al. with Panoptic-DeepLab masks) lifts each 2D instance into one of K channels
(channel 0 = no instance). Only the K largest instances of a frame (by 2D area, ties by smaller
id) get a channel; the rest are dropped (channel 0), as Dahnert's 15 + 1 channels drop extra
masks. The kept instances are assigned

- ``"random"``: a random permutation of 1..K (the paper's TD-PD), drawn per frame from
  ``generator``;
- ``"category"``: channels 1, 2, ... in order of category id, then area (largest first), then id
  (the paper's "category-sorted" ablation).
"""

from __future__ import annotations

from typing import Literal

import torch

IGNORE_INDEX = -100


def _per_frame_counts(ids: torch.Tensor, size: int) -> torch.Tensor:
    """(B, n) int64 ids in [0, size) -> (B, size) int64 histogram per frame."""
    b = ids.shape[0]
    offset = torch.arange(b, device=ids.device)[:, None] * size
    return torch.bincount((ids + offset).reshape(-1), minlength=b * size).view(b, size)


def assign_instance_channels(
    instance2d: torch.Tensor,
    instance_class: torch.Tensor | None = None,
    *,
    num_channels: int = 16,
    assignment: Literal["random", "category"] = "random",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Channel of every 2D instance id.

    Args:
        instance2d: (B, h, w) int64 instance ids, 0 = no instance.
        instance_class: (B, N + 1) int64 category of id i at index i; required for
            ``"category"``; N + 1 must exceed every id.
        num_channels: K, number of instance channels (channel 0 excluded).
        assignment: ``"random"`` or ``"category"`` (module docstring).
        generator: random source for ``"random"``.

    Returns:
        (B, N + 1) int64 channel in 1..K of each id, 0 for id 0, absent ids and dropped ones.
        N + 1 is ``instance_class.shape[1]`` when given, else max id + 1.
    """
    if instance2d.dim() != 3 or instance2d.dtype != torch.int64:
        raise ValueError(f"instance2d must be a (B, h, w) int64 tensor, got "
                         f"{tuple(instance2d.shape)} {instance2d.dtype}")
    if assignment not in ("random", "category"):
        raise ValueError(f"assignment must be 'random' or 'category', got {assignment!r}")
    if instance2d.numel() and int(instance2d.min()) < 0:
        raise ValueError("instance2d has negative ids")
    b = instance2d.shape[0]
    size = int(instance2d.max()) + 1 if instance2d.numel() else 1
    if instance_class is not None:
        if instance_class.dim() != 2 or instance_class.shape[0] != b:
            raise ValueError(f"instance_class must be (B={b}, N + 1), got "
                             f"{tuple(instance_class.shape)}")
        if instance_class.shape[1] < size:
            raise ValueError(f"instance_class has {instance_class.shape[1]} entries but "
                             f"instance2d holds id {size - 1}")
        size = instance_class.shape[1]
    elif assignment == "category":
        raise ValueError("assignment='category' needs instance_class")
    area = _per_frame_counts(instance2d.reshape(b, -1), size)
    area[:, 0] = 0
    # Stable sorts make the order reproducible: area descending, ties by id.
    by_area = torch.sort(-area, dim=1, stable=True).indices
    positions = torch.arange(size, device=area.device).expand(b, size)
    rank = torch.empty_like(by_area).scatter_(1, by_area, positions)
    kept = (area > 0) & (rank < num_channels)
    channel = torch.zeros(b, size, dtype=torch.int64, device=instance2d.device)
    if assignment == "random":
        perm = torch.rand(b, num_channels, generator=generator).argsort(1) + 1
        perm = perm.to(instance2d.device)
        channel[kept] = perm.gather(1, rank.clamp(max=num_channels - 1))[kept]
        return channel
    instance_class = instance_class.to(instance2d.device)
    category = torch.where(kept, instance_class, int(instance_class.max()) + 1)
    order = by_area.gather(1, torch.sort(category.gather(1, by_area), dim=1, stable=True).indices)
    position = torch.empty_like(order).scatter_(1, order, positions)
    channel[kept] = position[kept] + 1
    return channel


def instance_channel_targets(
    gt_instance3d: torch.Tensor,
    gt_instance2d: torch.Tensor,
    pred_instance2d: torch.Tensor,
    channel_of_pred: torch.Tensor,
    *,
    iou_threshold: float = 0.5,
) -> torch.Tensor:
    """3D instance target in channel space for TD-PD training.

    Each GT instance takes the channel of the predicted 2D instance that overlaps its 2D mask
    with IoU > ``iou_threshold`` (unique for 0.5); a GT instance without such a match, or
    matched to a dropped prediction (channel 0), gets ``IGNORE_INDEX`` (-100).

    Args:
        gt_instance3d: (B, G, G, G) int64 GT instance ids, 0 = stuff / free space.
        gt_instance2d: (B, h, w) int64 GT 2D instance ids (the same ids as in 3D).
        pred_instance2d: (B, h, w) int64 predicted 2D instance ids.
        channel_of_pred: (B, P + 1) int64 channel of each predicted id
            (``assign_instance_channels``).

    Returns:
        (B, G, G, G) int64: 0 where ``gt_instance3d`` is 0, else the channel or -100.
    """
    b = gt_instance3d.shape[0]
    for name, t in (("gt_instance3d", gt_instance3d), ("gt_instance2d", gt_instance2d),
                    ("pred_instance2d", pred_instance2d)):
        if t.dtype != torch.int64 or t.shape[0] != b or (t.numel() and int(t.min()) < 0):
            raise ValueError(f"{name} must be a non-negative int64 tensor with batch {b}, got "
                             f"{tuple(t.shape)} {t.dtype}")
    if gt_instance2d.shape != pred_instance2d.shape:
        raise ValueError(f"gt_instance2d {tuple(gt_instance2d.shape)} and pred_instance2d "
                         f"{tuple(pred_instance2d.shape)} differ in shape")
    num_pred = channel_of_pred.shape[1]
    if channel_of_pred.dim() != 2 or channel_of_pred.shape[0] != b or (
            pred_instance2d.numel() and int(pred_instance2d.max()) >= num_pred):
        raise ValueError(f"channel_of_pred {tuple(channel_of_pred.shape)} must be (B={b}, P + 1) "
                         "with P the largest predicted id")
    num_gt = int(max(gt_instance3d.max(), gt_instance2d.max())) + 1
    joint = _per_frame_counts(gt_instance2d.reshape(b, -1) * num_pred
                              + pred_instance2d.reshape(b, -1), num_gt * num_pred)
    joint = joint.view(b, num_gt, num_pred)
    union = joint.sum(2, keepdim=True) + joint.sum(1, keepdim=True) - joint
    iou = joint / union.clamp(min=1)
    iou[:, :, 0] = 0  # prediction id 0 is background, never a match
    best_iou, best = iou.max(2)  # (B, num_gt)
    channel = channel_of_pred.gather(1, best)
    channel = torch.where((best_iou > iou_threshold) & (channel > 0), channel, IGNORE_INDEX)
    channel[:, 0] = 0
    return channel.gather(1, gt_instance3d.reshape(b, -1)).view_as(gt_instance3d)
