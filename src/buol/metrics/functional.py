"""PRQ / RSQ / RRQ, functional form: ``_prq_update`` per batch, ``_prq_compute`` at the end.

``_prq_update`` does everything per frame (segments, surface masks, thickening, matching) and
returns per-category sums; sums are all that cross processes, so DDP gives the numbers of one
process. ``_prq_compute`` turns the summed state into percentages (``docs/prq.md``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from buol.classes import NUM_LOGITS, ClassTable
from buol.metrics.matching import match_segments
from buol.metrics.overlap import thickened_overlaps
from buol.metrics.protocol import Matching, PRQProtocol, SegmentRule, Thickening, prq_protocol
from buol.metrics.surface import SurfaceSegments, check_inputs, surface_segments


class PRQStats(NamedTuple):
    """Per-category sums, indexed by category id (length ``NUM_LOGITS``; index 0 unused).

    Attributes:
        iou: float64 sum of the IoUs of matched pairs.
        tp, fp, fn, n: int64 matched pairs, unmatched predictions, unmatched GT segments, GT
            segments.
    """

    iou: torch.Tensor
    tp: torch.Tensor
    fp: torch.Tensor
    fn: torch.Tensor
    n: torch.Tensor


def _prq_update(
    pred_semantic: torch.Tensor,
    pred_instance: torch.Tensor,
    gt_semantic: torch.Tensor,
    gt_instance: torch.Tensor,
    pred_distance: torch.Tensor | None = None,
    gt_distance: torch.Tensor | None = None,
    frustum_mask: torch.Tensor | None = None,
    *,
    protocol: PRQProtocol,
) -> PRQStats:
    """Per-category sums of a batch of frames; segments are matched within each frame only.

    Args:
        pred_semantic, pred_instance, gt_semantic, gt_instance: (B, X, Y, Z) or (X, Y, Z)
            integer volumes: category (0 = free space) and instance id (0 for stuff and
            unassigned voxels, thing ids unique within the frame).
        pred_distance, gt_distance: float unsigned (or signed: only |df| is used) distance
            fields in voxels, same shape; a voxel is on the surface when |df| < the protocol's
            threshold. None: every labelled voxel counts.
        frustum_mask: (X, Y, Z) or (B, X, Y, Z) bool, True inside the frustum; None = all.
        protocol: the rules (``prq_protocol``).

    Returns:
        The sums over the batch, on the inputs' device.

    Raises:
        ValueError: a tensor of the wrong dtype, shape or device, or labels outside the class
            table (the message names the argument).
    """
    frames = check_inputs(
        pred_semantic=pred_semantic,
        pred_instance=pred_instance,
        gt_semantic=gt_semantic,
        gt_instance=gt_instance,
        pred_distance=pred_distance,
        gt_distance=gt_distance,
        frustum_mask=frustum_mask,
    )
    device = pred_semantic.device
    rows = torch.zeros(5, NUM_LOGITS, dtype=torch.float64)
    for frame in frames:
        sides = []
        for side in ("pred", "gt"):
            sides.append(
                surface_segments(
                    frame[f"{side}_semantic"],
                    frame[f"{side}_instance"],
                    frame[f"{side}_distance"],
                    protocol=protocol,
                    names=(f"{side}_semantic", f"{side}_instance"),
                )
            )
        rows += _frame_rows(sides[1], sides[0], frame["frustum_mask"], protocol)
    iou, tp, fp, fn, n = rows.to(device)
    return PRQStats(iou=iou, tp=tp.long(), fp=fp.long(), fn=fn.long(), n=n.long())


def _frame_rows(
    gt: SurfaceSegments,
    pred: SurfaceSegments,
    frustum: torch.Tensor | None,
    protocol: PRQProtocol,
) -> torch.Tensor:
    """(5, NUM_LOGITS) float64 rows iou, tp, fp, fn, n of one frame, on the CPU."""
    gt_classes, pred_classes = gt.classes.tolist(), pred.classes.tolist()
    num_gt = [gt_classes.count(c) for c in range(NUM_LOGITS)]
    num_masks = [num_gt[c] + pred_classes.count(c) for c in range(NUM_LOGITS)]
    # Masks are numbered within their category: GT first, then predictions, in reference order.
    coords, group, member = [], [], []
    for side, classes, base in ((gt, gt_classes, [0] * NUM_LOGITS), (pred, pred_classes, num_gt)):
        seen = list(base)
        local = []
        for c in classes:
            local.append(seen[c])
            seen[c] += 1
        device = side.member.device
        coords.append(side.coords)
        group.append(side.classes.index_select(0, side.member))
        local = torch.tensor(local, dtype=torch.long, device=device)
        member.append(local.index_select(0, side.member))
    overlaps = thickened_overlaps(
        torch.cat(coords, dim=1),
        torch.cat(group),
        torch.cat(member),
        num_masks,
        grid_shape=gt.grid_shape,
        window=protocol.window,
        frustum=frustum,
    )
    flat = torch.cat([m.flatten() for m in overlaps.values()]).cpu() if overlaps else None
    rows = torch.zeros(5, NUM_LOGITS, dtype=torch.float64)
    offset = 0
    for category, matrix in overlaps.items():
        counts = flat[offset : offset + matrix.numel()].view(matrix.shape)
        offset += matrix.numel()
        iou_sum, num_tp = match_segments(
            counts, num_gt[category], threshold=protocol.iou_threshold, mode=protocol.matching
        )
        num_pred = num_masks[category] - num_gt[category]
        rows[:, category] += torch.tensor(
            [iou_sum, num_tp, num_pred - num_tp, num_gt[category] - num_tp, num_gt[category]],
            dtype=torch.float64,
        )
    return rows


def _prq_compute(
    iou: torch.Tensor,
    tp: torch.Tensor,
    fp: torch.Tensor,
    fn: torch.Tensor,
    n: torch.Tensor,
    *,
    class_table: ClassTable,
) -> dict[str, float]:
    """PRQ, RSQ, RRQ in percent from summed per-category state (indexed by category id).

    A category enters the means when it has GT segments (n > 0) and tp + fp + fn > 0; classes
    with only false positives are dropped, as in both references. Per category:
    PQ = iou / (tp + fp/2 + fn/2), SQ = iou / tp (0 when tp = 0), RQ = tp / (tp + fp/2 + fn/2).
    PRQ_th / PRQ_st are plain means over the included thing / stuff categories. A mean over no
    category is NaN.

    Returns:
        ``prq, rsq, rrq, prq_th, rsq_th, rrq_th, prq_st, rsq_st, rrq_st``; ``prq/<name>``,
        ``rsq/<name>``, ``rrq/<name>`` for included categories; ``tp/<name>``, ``fp/<name>``,
        ``fn/<name>`` for every category of the table.
    """
    iou_, tp_, fp_, fn_, n_ = (t.tolist() for t in (iou, tp, fp, fn, n))
    result: dict[str, float] = {}
    per_class: dict[int, tuple[float, float, float]] = {}
    for c in class_table.categories:
        denom = tp_[c] + 0.5 * fp_[c] + 0.5 * fn_[c]
        if n_[c] > 0 and denom > 0:
            sq = iou_[c] / tp_[c] if tp_[c] > 0 else 0.0
            per_class[c] = (100 * iou_[c] / denom, 100 * sq, 100 * tp_[c] / denom)
    for suffix, members in (
        ("", class_table.categories),
        ("_th", class_table.things),
        ("_st", class_table.stuff),
    ):
        values = [per_class[c] for c in members if c in per_class]
        for i, key in enumerate(("prq", "rsq", "rrq")):
            result[key + suffix] = sum(v[i] for v in values) / len(values) if values else math.nan
    for c, (pq, sq, rq) in per_class.items():
        name = class_table.name(c)
        result |= {f"prq/{name}": pq, f"rsq/{name}": sq, f"rrq/{name}": rq}
    for c in class_table.categories:
        name = class_table.name(c)
        result |= {
            f"tp/{name}": float(tp_[c]),
            f"fp/{name}": float(fp_[c]),
            f"fn/{name}": float(fn_[c]),
        }
    return result


def panoptic_reconstruction_quality(
    pred_semantic: torch.Tensor,
    pred_instance: torch.Tensor,
    gt_semantic: torch.Tensor,
    gt_instance: torch.Tensor,
    pred_distance: torch.Tensor | None = None,
    gt_distance: torch.Tensor | None = None,
    frustum_mask: torch.Tensor | None = None,
    *,
    protocol: SegmentRule = "dahnert",
    dataset: str = "front3d",
    class_table: ClassTable | None = None,
    thickening: Thickening = "shifted",
    matching: Matching = "greedy",
) -> dict[str, float]:
    """PRQ of a batch of frames, accumulated over the batch (arguments as ``_prq_update`` and
    ``prq_protocol``). Returns the dict of ``_prq_compute``."""
    rules = prq_protocol(
        protocol, dataset, class_table=class_table, thickening=thickening, matching=matching
    )
    stats = _prq_update(
        pred_semantic,
        pred_instance,
        gt_semantic,
        gt_instance,
        pred_distance,
        gt_distance,
        frustum_mask,
        protocol=rules,
    )
    return _prq_compute(*stats, class_table=rules.class_table)
