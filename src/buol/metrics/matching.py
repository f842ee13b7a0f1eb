"""One-to-one matching of the GT and predicted segments of one category in one frame."""

from __future__ import annotations

import torch

from buol.metrics.protocol import Matching


def match_segments(
    counts: torch.Tensor, num_gt: int, *, threshold: float, mode: Matching = "greedy"
) -> tuple[float, int]:
    """Match segments of one category; return (sum of matched IoUs, number of matches).

    ``greedy`` (the reference): for each GT segment in order, the first unmatched prediction in
    order with IoU strictly above ``threshold`` is its match. ``optimal`` (a departure): the
    one-to-one assignment among pairs above the threshold with the largest total IoU.

    Args:
        counts: (K, K) int64 CPU tensor from ``thickened_overlaps``; members 0..num_gt-1 are GT
            segments, the rest predictions, each in reference order.
        num_gt: number of GT segments.
        threshold: IoU threshold (exclusive).
        mode: ``"greedy"`` or ``"optimal"``.

    Returns:
        (iou_sum, tp). IoU = |A ∩ B| / |A ∪ B|, 0 when the union is empty.
    """
    area = counts.diagonal()
    inter = counts[:num_gt, num_gt:].double()
    union = area[:num_gt, None] + area[None, num_gt:] - counts[:num_gt, num_gt:]
    iou = torch.where(union > 0, inter / union.clamp(min=1), 0.0)
    # Integer counts decide the threshold exactly (IoU exactly 0.25 must not match).
    passes = (inter > threshold * union.double()) & (union > 0)
    if mode == "optimal":
        pairs = _optimal(iou, passes)
    else:
        pairs = _greedy(passes.tolist())
    return sum(iou[g, p].item() for g, p in pairs), len(pairs)


def _greedy(passes: list[list[bool]]) -> list[tuple[int, int]]:
    taken: set[int] = set()
    pairs = []
    for g, row in enumerate(passes):
        p = next((p for p, ok in enumerate(row) if ok and p not in taken), None)
        if p is not None:
            taken.add(p)
            pairs.append((g, p))
    return pairs


def _optimal(iou: torch.Tensor, passes: torch.Tensor) -> list[tuple[int, int]]:
    if not passes.any():
        return []
    from scipy.optimize import linear_sum_assignment  # departure only; a small CPU matrix

    weight = torch.where(passes, iou, 0.0).numpy()
    rows, cols = linear_sum_assignment(weight, maximize=True)
    return [(g, p) for g, p in zip(rows.tolist(), cols.tolist()) if passes[g, p]]
