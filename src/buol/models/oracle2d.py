"""Ground-truth 2D priors in the 2D model's output format: the 3D stage's upper bound.

Feeding these to the lifting instead of the frozen 2D model's predictions measures how much
PRQ the 3D stage loses to 2D errors (``model.stage3d.oracle2d=true``).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

IGNORE = 255


def oracle_outputs(
    batch: dict[str, Tensor], *, num_classes: int, confidence: float = 10.0
) -> dict[str, Tensor]:
    """``Model2D`` outputs that reproduce the batch's 2D targets.

    Args:
        batch: collated targets (docs/design.md): ``semantic2d`` (B, h, w) int64 (255 =
            ignore, treated as class 0), ``center2d`` (B, 1, h, w), ``offset2d`` (B, 2, h, w)
            pixels, ``depth`` (B, h, w) metres (0 = invalid), ``occupancy2d`` (B, M, h, w) 0/1.
        num_classes: C, semantic logits.
        confidence: logit magnitude: the GT class / occupied planes get +confidence, the rest
            -confidence, so softmax / sigmoid are within e^-20 of one-hot.

    Returns:
        ``semantic2d`` (B, C, h, w), ``center2d``, ``offset2d``, ``depth`` (B, 1, h, w) and
        ``occupancy2d`` (B, M, h, w) logits, float32.
    """
    semantic = batch["semantic2d"].masked_fill(batch["semantic2d"] == IGNORE, 0)
    if semantic.numel() and int(semantic.max()) >= num_classes:
        raise ValueError(f"batch['semantic2d'] has classes >= num_classes={num_classes}")
    one_hot = F.one_hot(semantic, num_classes).permute(0, 3, 1, 2).float()
    return {
        "semantic2d": (2 * one_hot - 1) * confidence,
        "center2d": batch["center2d"].float(),
        "offset2d": batch["offset2d"].float(),
        "depth": batch["depth"].float().unsqueeze(1),
        "occupancy2d": (2 * batch["occupancy2d"].float() - 1) * confidence,
    }
