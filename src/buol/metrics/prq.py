"""``PanopticReconstructionQuality``: the torchmetrics wrapper of the functional PRQ."""

from __future__ import annotations

from typing import Literal

import torch
from torchmetrics import Metric

from buol.classes import NUM_LOGITS, ClassTable
from buol.metrics.functional import _prq_compute, _prq_update
from buol.metrics.protocol import Matching, SegmentRule, Thickening, prq_protocol


class PanopticReconstructionQuality(Metric):
    """PRQ / RSQ / RRQ of panoptic 3D reconstructions, accumulated over a dataset.

    Per frame, GT and predicted segments are built by the protocol's rule, each mask is cut to
    its surface voxels (|df| < 1, or < 2 for BUOL on Matterport, optionally max-pooled to half
    resolution), thickened by the shifted 3x3x3 box and restricted to the frustum. Each GT
    segment in order takes the first unmatched same-category prediction with IoU > 0.25.
    tp, fp, fn, n and the IoU sum are summed per category over all frames (and processes);
    ``compute`` averages PQ = iou / (tp + fp/2 + fn/2), SQ, RQ over categories with GT.
    Full rules and departures: ``docs/prq.md``.

    ``update(pred_semantic, pred_instance, gt_semantic, gt_instance, pred_distance=None,
    gt_distance=None, frustum_mask=None)`` takes (B, X, Y, Z) or (X, Y, Z) integer volumes
    (stuff with instance 0, thing ids unique per frame), float distance fields in voxels and a
    bool frustum mask (see ``_prq_update``). GT instance filtering is the data layer's job.

    Args:
        protocol: reference evaluator, ``"dahnert"`` or ``"buol"``.
        dataset: ``"front3d"`` or ``"matterport"``.
        class_table: accepted categories, default ``MATTERPORT`` (both references' table).
        thickening: ``"shifted"`` (reference), ``"centred"`` or ``"none"`` (departures).
        matching: ``"greedy"`` (reference) or ``"optimal"`` (departure).
        kwargs: passed to ``torchmetrics.Metric``.

    Example:
        >>> metric = PanopticReconstructionQuality(protocol="buol", dataset="front3d")
        >>> sem = torch.zeros(8, 8, 8, dtype=torch.long); sem[2:4, 2:4, 2:4] = 3
        >>> ins = (sem == 3).long()
        >>> metric.update(sem, ins, sem, ins)
        >>> metric.compute()["prq"]
        100.0
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False
    iou: torch.Tensor
    tp: torch.Tensor
    fp: torch.Tensor
    fn: torch.Tensor
    n: torch.Tensor

    def __init__(
        self,
        protocol: SegmentRule = "dahnert",
        dataset: Literal["front3d", "matterport"] = "front3d",
        *,
        class_table: ClassTable | None = None,
        thickening: Thickening = "shifted",
        matching: Matching = "greedy",
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.protocol = prq_protocol(
            protocol, dataset, class_table=class_table, thickening=thickening, matching=matching
        )
        self.add_state("iou", torch.zeros(NUM_LOGITS, dtype=torch.float64), dist_reduce_fx="sum")
        for name in ("tp", "fp", "fn", "n"):
            self.add_state(name, torch.zeros(NUM_LOGITS, dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self,
        pred_semantic: torch.Tensor,
        pred_instance: torch.Tensor,
        gt_semantic: torch.Tensor,
        gt_instance: torch.Tensor,
        pred_distance: torch.Tensor | None = None,
        gt_distance: torch.Tensor | None = None,
        frustum_mask: torch.Tensor | None = None,
    ) -> None:
        stats = _prq_update(
            pred_semantic,
            pred_instance,
            gt_semantic,
            gt_instance,
            pred_distance,
            gt_distance,
            frustum_mask,
            protocol=self.protocol,
        )
        self.iou += stats.iou
        self.tp += stats.tp
        self.fp += stats.fp
        self.fn += stats.fn
        self.n += stats.n

    def compute(self) -> dict[str, float]:
        return _prq_compute(
            self.iou, self.tp, self.fp, self.fn, self.n, class_table=self.protocol.class_table
        )
