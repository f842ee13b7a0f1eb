"""The segments of a panoptic volume as plain records (what ``NAME.json`` lists)."""

from __future__ import annotations

import numpy as np

from buol.classes import CATEGORY_NAMES, LABEL_DIVISOR
from buol.geometry import FrustumGrid


def segment_table(
    semantic: np.ndarray, instance: np.ndarray, grid: FrustumGrid, things: tuple[int, ...]
) -> list[dict]:
    """One record per segment: things per instance id, stuff per category.

    Args:
        semantic, instance: (G, G, G) integer categories (0 = free) and thing ids (0 = stuff).
        grid: the volume's frustum grid (for metres).
        things: thing category ids.

    Returns:
        Records ``id`` (panoptic id = category * 1000 + instance), ``category``, ``name``,
        ``thing``, ``instance``, ``voxels`` (count), ``bbox_min`` / ``bbox_max`` (camera x, y,
        z of the voxel centres, metres) and ``center`` (mean, metres), sorted by id.
    """
    flat = np.flatnonzero(semantic.reshape(-1) > 0)
    if not len(flat):
        return []
    category = semantic.reshape(-1)[flat].astype(np.int64)
    ident = instance.reshape(-1)[flat].astype(np.int64) * np.isin(category, things)
    panoptic = category * LABEL_DIVISOR + ident
    ids, inverse, counts = np.unique(panoptic, return_inverse=True, return_counts=True)
    ijk = np.stack(np.unravel_index(flat, semantic.shape), axis=1)
    xyz = grid.voxel_to_camera(ijk).numpy()
    lo = np.full((len(ids), 3), np.inf)
    hi = np.full((len(ids), 3), -np.inf)
    np.minimum.at(lo, inverse, xyz)
    np.maximum.at(hi, inverse, xyz)
    mean = np.stack([np.bincount(inverse, xyz[:, a], len(ids)) for a in range(3)], 1)
    mean /= counts[:, None]
    records = []
    for row, pid in enumerate(ids.tolist()):
        cat, inst = divmod(pid, LABEL_DIVISOR)
        records.append({
            "id": pid, "category": cat, "name": CATEGORY_NAMES.get(cat, str(cat)),
            "thing": cat in things, "instance": inst, "voxels": int(counts[row]),
            "bbox_min": _metres(lo[row]), "bbox_max": _metres(hi[row]),
            "center": _metres(mean[row]),
        })  # fmt: skip
    return records


def _metres(values: np.ndarray) -> list[float]:
    return [round(float(v), 4) for v in values]
