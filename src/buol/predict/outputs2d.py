"""``predict.py save_2d=true``: the 2D heads of one frame as ``NAME_2d.npz``.

The arrays are the frozen 2D model's outputs at the lifting resolution (h, w) exactly as the
lifting reads them (no post-processing), so anyone can compare them with another
implementation (the official network's ``depth``, ``center``, ``offset`` ... at 120 x 160).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from torch import Tensor

from buol.atomic import atomic_write
from buol.classes import CATEGORY_NAMES, NUM_LOGITS

SUFFIX = "_2d.npz"
CLASS_NAMES = np.array(["void"] + [CATEGORY_NAMES[c] for c in range(1, NUM_LOGITS)])


def arrays_2d(out2d: dict[str, Tensor], b: int) -> dict[str, np.ndarray]:
    """Frame ``b`` of the 2D model's outputs as the ``NAME_2d.npz`` arrays.

    Args:
        out2d: ``Model2D`` outputs, (B, C, h, w) each.
        b: frame index.

    Returns:
        ``depth`` (h, w) float32 metres; ``center`` (h, w) float32 heatmap; ``offset`` (2, h, w)
        float32 (dy, dx) pixels at (h, w), the official head's channel order;
        ``occupancy_logits`` (M, h, w) and ``semantic_logits`` (13, h, w) float32; ``semantic``
        (h, w) int64 argmax in buol's class ids; ``class_names`` (13,) str, id -> name.
    """

    def get(key: str) -> np.ndarray:
        return out2d[key][b].detach().float().cpu().numpy()

    logits = get("semantic2d")
    arrays = {
        "depth": get("depth")[0],
        "center": get("center2d")[0],
        "offset": get("offset2d"),
        "semantic_logits": logits,
        "semantic": logits.argmax(0).astype(np.int64),
        "class_names": CLASS_NAMES,
    }
    if "occupancy2d" in out2d:  # the multi-plane occupancy of BUOL's 2D model
        arrays["occupancy_logits"] = get("occupancy2d")
    return arrays


def save_2d(out: Path, name: str, out2d: dict[str, Tensor], b: int) -> Path:
    """Write ``out/NAME_2d.npz`` (``arrays_2d``) atomically; returns its path."""
    arrays = arrays_2d(out2d, b)
    path = Path(out) / f"{name}{SUFFIX}"

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **arrays)

    return atomic_write(path, write)
