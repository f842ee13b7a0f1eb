"""Ground-truth 2D priors in the 2D model's output format: the 3D stage's upper bound.

Feeding these to the lifting instead of the frozen 2D model's predictions measures how much
PRQ the 3D stage loses to 2D errors (``model.stage3d.oracle2d=true``). Replacing only some
outputs (``model.stage3d.oracle2d=[depth,occupancy2d]``: the geometry from ground truth, the
semantics and centers from the 2D model) says which 2D error costs the PRQ.
``scale_depth_error`` shrinks the 2D model's depth error instead of removing it: how good the
trained depth has to be (``model.stage3d.depth_error_scale``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

IGNORE = 255
KEYS = ("semantic2d", "center2d", "offset2d", "depth", "occupancy2d")


def oracle_keys(option: bool | Sequence[str] | None) -> tuple[str, ...]:
    """The 2D outputs that ``oracle2d`` replaces by ground truth: all (true), none (false or
    null), or the listed ones (a subset of ``KEYS``)."""
    if option is None or isinstance(option, bool):
        return KEYS if option else ()
    if isinstance(option, str):
        raise ValueError(f"oracle2d={option!r}: give true, false or a list of {list(KEYS)}")
    keys = tuple(dict.fromkeys(str(k) for k in option))
    unknown = [k for k in keys if k not in KEYS]
    if unknown:
        raise ValueError(f"oracle2d: unknown 2D outputs {unknown}; choose from {list(KEYS)}")
    return keys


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


def with_ground_truth(
    predicted: dict[str, Tensor] | None,
    batch: dict[str, Tensor],
    keys: Sequence[str],
    *,
    num_classes: int,
) -> dict[str, Tensor]:
    """``predicted`` with the outputs named in ``keys`` replaced by ``oracle_outputs(batch)``
    (``predicted`` may be None when ``keys`` names all of ``KEYS``)."""
    oracle = oracle_outputs(batch, num_classes=num_classes)
    if predicted is None:
        if set(keys) != set(KEYS):
            raise ValueError(f"oracle2d={list(keys)} replaces only some 2D outputs: give them")
        return oracle
    return {**predicted, **{k: oracle[k] for k in keys}}


def scale_depth_error(predicted: Tensor, target: Tensor, scale: float) -> Tensor:
    """The predicted depth with its error scaled: ``target + scale * (predicted - target)``.

    Args:
        predicted: (B, 1, h, w) metres, the 2D model's depth.
        target: (B, h, w) metres, the ground truth; 0 = invalid, where ``predicted`` is kept.
        scale: the share of the error kept, in [0, 1]: 1 is the model, 0 the ground truth.

    Returns:
        (B, 1, h, w) float32 metres, the same pixelwise error structure at ``scale`` its size.
    """
    if not 0.0 <= scale <= 1.0:
        raise ValueError(f"depth_error_scale must be in [0, 1], got {scale}")
    if predicted.shape != (target.shape[0], 1, *target.shape[1:]):
        raise ValueError(
            f"predicted depth {tuple(predicted.shape)} does not match the target "
            f"{tuple(target.shape)} as (B, 1, h, w) against (B, h, w)"
        )
    # float32 like oracle_outputs: under bf16 autocast the prediction is bfloat16, and rounding
    # the ground truth to it would make scale 0 differ from oracle2d=[depth].
    predicted, gt = predicted.float(), target.float().unsqueeze(1)
    return torch.where(gt > 0, gt + scale * (predicted - gt), predicted)
