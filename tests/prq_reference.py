"""Naive PRQ: a literal, loop-over-segments NumPy transcription of the reference evaluators.

Written independently of ``buol.metrics`` (dense boolean masks, a dict of segments, shifted
copies for thickening, a scan for matching) so that tests and ``benchmarks/prq.py`` can compare
the vectorised metric against it. Rules: ``docs/prq.md`` and
``/work/shared/reference/front3d-format-and-prq.md`` §6, §8.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

CATEGORIES = tuple(range(1, 13))
THINGS = tuple(range(1, 10))
NAMES = {1: "cabinet", 2: "bed", 3: "chair", 4: "sofa", 5: "table", 6: "desk", 7: "dresser",
         8: "lamp", 9: "other_furniture", 10: "wall", 11: "floor", 12: "ceiling"}  # fmt: skip
OFFSETS = {"shifted": (0, 1, 2), "centred": (-1, 0, 1), "none": (0,)}


def segments_dahnert(sem: np.ndarray, ins: np.ndarray) -> list[tuple[np.ndarray, int]]:
    """Thing ids ascending (majority label without 0/10/11), then wall, then floor."""
    out = []
    for k in sorted(set(np.unique(ins).tolist()) - {0}):
        mask = (ins == k) & ~np.isin(sem, (0, 10, 11))
        if not mask.any():
            continue  # only stuff / free space carries the id: no thing segment
        out.append((mask, int(np.bincount(sem[mask]).argmax())))
    out.append((sem == 10, 10))
    out.append((sem == 11, 11))
    return out


def segments_buol(sem: np.ndarray, ins: np.ndarray, stuff=(10, 11, 12)) -> list:
    """Every non-zero panoptic id in ascending order; class = id // divisor."""
    divisor = 1 << 32
    ins = ins.astype(np.int64)
    pan = np.zeros(sem.shape, dtype=np.int64)
    for c in np.unique(sem).tolist():
        if c == 0:
            continue
        voxels = sem == c
        if c in stuff:
            pan[voxels] = c * divisor
        else:
            pan[voxels & (ins > 0)] = c * divisor + ins[voxels & (ins > 0)]
    return [(pan == pid, int(pid // divisor)) for pid in np.unique(pan).tolist() if pid != 0]


def maxpool(mask: np.ndarray) -> np.ndarray:
    """Max-pool, kernel 3, stride 2, padding 1."""
    padded = np.pad(mask, 1)
    size = [(s - 1) // 2 + 1 for s in mask.shape]
    out = np.zeros(size, dtype=bool)
    for a, b, c in itertools.product(range(3), repeat=3):
        out |= padded[a::2, b::2, c::2][: size[0], : size[1], : size[2]]
    return out


def thicken(mask: np.ndarray, offsets=(0, 1, 2)) -> np.ndarray:
    """Every set voxel also sets voxel + (a, b, c) for a, b, c in offsets; outside is dropped."""
    out = np.zeros_like(mask)
    for shift in itertools.product(offsets, repeat=3):
        src = tuple(slice(max(0, -a), n - max(0, a)) for a, n in zip(shift, mask.shape))
        dst = tuple(slice(max(0, a), n - max(0, -a)) for a, n in zip(shift, mask.shape))
        out[dst] |= mask[src]
    return out


def frame_masks(sem, ins, df, frustum, *, rule, tau, downsample, thickening, stuff):
    segs = segments_dahnert(sem, ins) if rule == "dahnert" else segments_buol(sem, ins, stuff)
    surface = np.ones(sem.shape, dtype=bool) if df is None else np.abs(df) < tau
    if frustum is not None and downsample:
        frustum = frustum[::2, ::2, ::2]
    out = []
    for mask, cls in segs:
        mask = mask & surface
        if downsample:
            mask = maxpool(mask)
        mask = thicken(mask, OFFSETS[thickening])
        if frustum is not None:
            mask = mask & frustum
        out.append((mask, cls))
    return out


def accumulate(stats, gt, pred, threshold=0.25):
    """Greedy first match, in dictionary order, IoU strictly above the threshold."""
    matched = set()
    for g_mask, g_cls in gt:
        stats["n"][g_cls] += 1
        for j, (p_mask, p_cls) in enumerate(pred):
            if j in matched or p_cls != g_cls:
                continue
            union = int((g_mask | p_mask).sum())
            iou = int((g_mask & p_mask).sum()) / union if union > 0 else 0.0
            if iou > threshold:
                matched.add(j)
                stats["tp"][g_cls] += 1
                stats["iou"][g_cls] += iou
                break
        else:
            stats["fn"][g_cls] += 1
    for j, (_, p_cls) in enumerate(pred):
        if j not in matched:
            stats["fp"][p_cls] += 1


def reference_prq(frames, *, rule="dahnert", dataset="front3d", thickening="shifted",
                  categories=CATEGORIES, things=THINGS) -> dict[str, float]:  # fmt: skip
    """Score frames given as dicts of NumPy (X, Y, Z) arrays (keys as the metric's update)."""
    tau = 2.0 if (rule, dataset) == ("buol", "matterport") else 1.0
    downsample = (rule, dataset) == ("buol", "matterport")
    stuff = tuple(c for c in categories if c not in things)
    stats = {k: dict.fromkeys(CATEGORIES, 0) for k in ("iou", "tp", "fp", "fn", "n")}
    for f in frames:
        common = dict(rule=rule, tau=tau, downsample=downsample, thickening=thickening,
                      stuff=stuff)  # fmt: skip
        gt = frame_masks(f["gt_semantic"], f["gt_instance"], f.get("gt_distance"),
                         f.get("frustum_mask"), **common)  # fmt: skip
        pred = frame_masks(f["pred_semantic"], f["pred_instance"], f.get("pred_distance"),
                           f.get("frustum_mask"), **common)  # fmt: skip
        accumulate(stats, gt, pred)
    return summarise(stats, categories, things)


def summarise(stats, categories, things) -> dict[str, float]:
    pq, sq, rq = {}, {}, {}
    for c in categories:
        tp, fp, fn = stats["tp"][c], stats["fp"][c], stats["fn"][c]
        if stats["n"][c] > 0 and tp + fp + fn > 0:
            pq[c] = 100 * stats["iou"][c] / (tp + fp / 2 + fn / 2)
            sq[c] = 100 * stats["iou"][c] / tp if tp > 0 else 0.0
            rq[c] = 100 * tp / (tp + fp / 2 + fn / 2)
    out = {}
    groups = {"": categories, "_th": things, "_st": [c for c in categories if c not in things]}
    for suffix, group in groups.items():
        for key, table in (("prq", pq), ("rsq", sq), ("rrq", rq)):
            vals = [table[c] for c in group if c in table]
            out[key + suffix] = sum(vals) / len(vals) if vals else math.nan
    for c in pq:
        out |= {f"prq/{NAMES[c]}": pq[c], f"rsq/{NAMES[c]}": sq[c], f"rrq/{NAMES[c]}": rq[c]}
    for c in categories:
        for key in ("tp", "fp", "fn"):
            out[f"{key}/{NAMES[c]}"] = float(stats[key][c])
    return out


def assert_same(result: dict[str, float], expected: dict[str, float]) -> None:
    """Same keys; equal values (NaN where the other is NaN), up to float rounding."""
    assert result.keys() == expected.keys()
    for key, value in expected.items():
        assert math.isnan(value) == math.isnan(result[key]), key
        if not math.isnan(value):
            assert abs(result[key] - value) <= 1e-9 * max(1.0, abs(value)), (key, result[key])
