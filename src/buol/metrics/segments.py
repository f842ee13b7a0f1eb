"""Segments of a panoptic volume, in the order of each reference evaluator.

Input convention: ``semantic`` holds categories (0 = free space), ``instance`` holds thing
instance ids unique within the frame (0 = none). Voxels of a stuff category belong to that
category's stuff segment whatever their instance id (both references let stuff overwrite thing
ids), voxels of free space never belong to a segment, and thing voxels with instance 0 belong to
none (that is how instances dropped by a loader vanish from the ground truth).

Rules (``docs/prq.md``):

- ``dahnert``: one segment per instance id > 0 present on a thing-capable voxel (any label but
  0, wall, floor), in ascending id order; its class is the majority label of those voxels
  (ties: smallest label). Then wall (all voxels labelled 10), then floor (all labelled 11); both
  always exist, even when empty. Other stuff (ceiling) with instance 0 forms no segment.
- ``buol``: one segment per present panoptic id c * 1000 + k in ascending order, i.e. per
  (category, instance) pair of thing voxels with instance > 0 and per stuff category present,
  ordered by category, then instance id. The class is the voxel label.

Which GT instances exist (Dahnert's 2D filter: more than 200 pixels, at most 15 instances;
BUOL's 2D-visible things) is decided by the data layer before the metric sees the volumes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from buol.classes import FLOOR, NUM_LOGITS, VOID, WALL, ClassTable, is_in
from buol.metrics.protocol import SegmentRule


@dataclass(frozen=True)
class Segments:
    """Segments of one frame.

    Attributes:
        index: int64, the shape of the inputs; segment of each voxel in [0, S), -1 for none.
        classes: (S,) int64 category of each segment, in the reference's dictionary order.
    """

    index: torch.Tensor
    classes: torch.Tensor

    def __len__(self) -> int:
        return self.classes.numel()


def build_segments(
    semantic: torch.Tensor,
    instance: torch.Tensor,
    *,
    rule: SegmentRule,
    class_table: ClassTable,
) -> Segments:
    """Segments of a (semantic, instance) volume under a reference rule (module docstring).

    The rules only look at labelled voxels, so passing the 1D lists of labelled voxels gives the
    same segments as passing the dense volume.

    Args:
        semantic: integer tensor of categories in {0} and ``class_table.categories``, any shape.
        instance: integer tensor of instance ids >= 0 (< 2^31), same shape.
        rule: ``"dahnert"`` or ``"buol"``.
        class_table: which categories are stuff.

    Returns:
        The segments, on the inputs' device.

    Raises:
        ValueError: shapes differ or the rule is unknown.
    """
    if semantic.shape != instance.shape:
        raise ValueError(
            f"semantic {tuple(semantic.shape)} and instance {tuple(instance.shape)} differ"
        )
    semantic, instance = semantic.long(), instance.long()
    if rule == "dahnert":
        return _dahnert(semantic, instance)
    if rule == "buol":
        return _buol(semantic, instance, class_table)
    raise ValueError(f"rule must be 'dahnert' or 'buol', got {rule!r}")


def _dahnert(semantic: torch.Tensor, instance: torch.Tensor) -> Segments:
    thing = (instance > 0) & (semantic != VOID) & (semantic != WALL) & (semantic != FLOOR)
    ids, member = _rank(instance[thing])
    count = ids.numel()
    votes = torch.bincount(member * NUM_LOGITS + semantic[thing], minlength=count * NUM_LOGITS)
    # argmax returns the first maximum, i.e. the smallest label on ties, as the reference.
    thing_classes = votes.view(count, NUM_LOGITS).argmax(dim=1)
    index = torch.full_like(semantic, -1)
    index[thing] = member
    index[semantic == WALL] = count
    index[semantic == FLOOR] = count + 1
    stuff = torch.tensor([WALL, FLOOR], dtype=torch.long, device=semantic.device)
    return Segments(index=index, classes=torch.cat((thing_classes, stuff)))


def _buol(semantic: torch.Tensor, instance: torch.Tensor, class_table: ClassTable) -> Segments:
    stuff = is_in(semantic, class_table.stuff)
    present = (semantic != VOID) & (stuff | (instance > 0))
    things = torch.where(stuff, 0, instance)[present]
    radix = int(things.max()) + 1 if things.numel() else 1
    keys = semantic[present] * radix + things
    ids, member = _rank(keys)  # sorted: category, then instance
    index = torch.full_like(semantic, -1)
    index[present] = member
    return Segments(index=index, classes=ids // radix)


def _rank(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sorted distinct values of a 1D int64 tensor >= 0 and the rank of each value among them.

    Same as ``torch.unique(values, return_inverse=True)``; a presence table replaces the sort
    when the values span a small range (instance ids usually do).
    """
    top = int(values.max()) + 1 if values.numel() else 0
    if top > 4 * values.numel() + 4096:
        return torch.unique(values, return_inverse=True)
    present = torch.zeros(top, dtype=torch.bool, device=values.device)
    present[values] = True
    return present.nonzero().squeeze(1), (present.cumsum(0) - 1)[values]
