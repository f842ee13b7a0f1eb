"""PRQ per frame at 256^3: the vectorised metric against the naive port, side by side.

The frame is a synthetic room filling most of the 3D-Front frustum (walls, floor, 17 box-shaped
things of 2-voxel-thick surfaces: 19 GT segments, 125k labelled voxels) and a prediction with
shifted, missed, extra and relabelled things (19 segments, labelled on 3 voxel layers of which 2
are surface).
When ``../shared/reference-data`` exists the real frustum mask is used and the real 3D-Front
sample (6 GT segments, a perturbed prediction) is timed as a second frame. The naive port is
``tests/prq_reference.py``; both must agree, or the benchmark fails.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/prq.py [--threads 2] [--repeats 5]
        [--device cpu|cuda] [--no-naive]

Leave ``OMP_WAIT_POLICY`` unset: the metric runs a few hundred small tensor ops per frame, and
with ``PASSIVE`` (which ``train.py`` sets for training) every parallel region waits for
sleeping threads to wake up, which made the 2-thread metric about 1.8x slower (measured).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from buol.metrics import panoptic_reconstruction_quality

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
REFERENCE = ROOT.parent / "shared" / "reference-data"
G = 256


def room(frustum: np.ndarray | None, seed: int = 0) -> dict[str, np.ndarray]:
    """Synthetic GT and prediction (module docstring), labels kept inside the frustum."""
    rng = np.random.default_rng(seed)
    gt_sem, gt_ins = np.zeros((G, G, G), np.int64), np.zeros((G, G, G), np.int64)
    pred_sem, pred_ins = gt_sem.copy(), gt_ins.copy()
    pred_df = np.full((G, G, G), 3.0, np.float32)
    for x0, x1, y0, y1, z0, z1, c in (
        (24, 232, 60, 210, 200, 202, 10),  # back wall
        (24, 26, 60, 210, 40, 202, 10),  # left wall
        (230, 232, 60, 210, 40, 202, 10),  # right wall
        (24, 232, 60, 62, 40, 202, 11),  # floor
    ):
        gt_sem[x0:x1, y0:y1, z0:z1] = c
        pred_sem[x0:x1, y0:y1, z0:z1] = c
        pred_df[x0:x1, y0:y1, z0:z1] = 0.5
    for k in range(1, 18):
        size = rng.integers(12, 40, 3)
        lo = np.array([rng.integers(50, 206 - size[0]), 62, rng.integers(90, 198 - size[2])])
        category = int(rng.integers(1, 10))
        _shell(gt_sem, gt_ins, lo, size, category, k, 2)
        if k == 5:
            continue  # missed
        shift = rng.integers(-2, 3, 3) * (k % 3 != 0)
        shift[1] = 0
        label = category % 9 + 1 if k == 7 else category  # one relabelled
        layer = _shell(pred_sem, pred_ins, lo + shift, size, label, k, 3)
        pred_df[layer] = 1.2  # labelled but off the surface
        pred_df[(pred_ins == k) & ~layer] = 0.5
    extra = _shell(pred_sem, pred_ins, np.array([120, 150, 120]), np.array([20, 20, 20]), 8, 40, 2)
    pred_df[extra] = 0.5
    if frustum is not None:  # as in 3D-Front, every labelled voxel lies inside the frustum
        for vol in (gt_sem, gt_ins, pred_sem, pred_ins):
            vol[~frustum] = 0
    gt_df = np.where(gt_sem > 0, 0.5, 3.0).astype(np.float32)
    return {"pred_semantic": pred_sem, "pred_instance": pred_ins, "gt_semantic": gt_sem,
            "gt_instance": gt_ins, "pred_distance": pred_df, "gt_distance": gt_df}  # fmt: skip


def _shell(sem, ins, lo, size, category, instance, thickness) -> np.ndarray:
    """Label the 5 visible faces (no bottom) of a box; return the innermost labelled layer."""
    hi = lo + size
    box = (slice(lo[0], hi[0]), slice(lo[1], hi[1]), slice(lo[2], hi[2]))
    t = thickness
    inner = (slice(lo[0] + t, hi[0] - t), slice(lo[1], hi[1] - t), slice(lo[2] + t, hi[2] - t))
    solid = np.zeros(sem.shape, bool)
    solid[box] = True
    solid[inner] = False
    sem[solid], ins[solid] = category, instance
    core = (slice(lo[0] + t - 1, hi[0] - t + 1), slice(lo[1], hi[1] - t + 1),
            slice(lo[2] + t - 1, hi[2] - t + 1))  # fmt: skip
    layer = np.zeros(sem.shape, bool)
    layer[core] = True
    layer[inner] = False
    return layer & solid


def sample() -> dict[str, np.ndarray] | None:
    folder = REFERENCE / "front3d-sample"
    if not folder.is_dir():
        return None
    seg = np.load(folder / "segmentation_0007.mapped.npz")["data"].astype(np.int64)
    gt_df = np.load(folder / "geometry_0007.npz")["data"].astype(np.float32)
    pred_sem, pred_ins = np.roll(seg[0], 1, axis=0), np.roll(seg[1], 1, axis=0)
    pred_sem[pred_ins == 24], pred_ins[pred_ins == 24] = 0, 0
    return {"pred_semantic": pred_sem, "pred_instance": pred_ins, "gt_semantic": seg[0],
            "gt_instance": seg[1], "pred_distance": np.roll(gt_df, 1, axis=0),
            "gt_distance": gt_df}  # fmt: skip


def timed(fn, repeats: int) -> tuple[float, float, object]:
    """(min wall seconds, min process CPU seconds, last result) over the repeats."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        wall, cpu = time.perf_counter(), time.process_time()
        out = fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return min(walls), min(cpus), out


def compare(name: str, frame: dict[str, np.ndarray], args: argparse.Namespace) -> None:
    tensors = {k: torch.from_numpy(v).to(args.device) for k, v in frame.items()}
    for protocol, dataset in (("dahnert", "front3d"), ("buol", "front3d"), ("buol", "matterport")):
        kwargs = dict(protocol=protocol, dataset=dataset)

        def fast(kwargs=kwargs):
            return panoptic_reconstruction_quality(**tensors, **kwargs)

        fast()  # warm-up
        wall, cpu, result = timed(fast, args.repeats)
        line = f"{name:16s} {protocol:7s} {dataset:10s} metric {wall * 1e3:6.1f} ms"
        line += f" ({cpu * 1e3:6.1f} ms cpu)"
        if not args.no_naive:
            from prq_reference import assert_same, reference_prq

            def naive(kw=kwargs):
                return reference_prq([frame], rule=kw["protocol"], dataset=kw["dataset"])

            slow, _, expected = timed(naive, 1)
            assert_same(result, expected)
            line += f"  naive {slow * 1e3:8.0f} ms  ratio {slow / wall:6.0f}x  equal"
        print(line, f" PRQ {result['prq']:.2f}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-naive", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    frustum = np.load(REFERENCE / "frustum_mask.npz")["mask"] if REFERENCE.is_dir() else None
    frames = {"synthetic room": room(frustum)}
    if (real := sample()) is not None:
        frames["3D-Front sample"] = real
    print(
        f"device {args.device}, {torch.get_num_threads()} threads, min of {args.repeats} runs, "
        f"load average {os.getloadavg()[0]:.1f}, "
        f"OMP_WAIT_POLICY {os.environ.get('OMP_WAIT_POLICY', 'unset')}"
    )
    for name, frame in frames.items():
        sizes = {s: int((frame[f"{s}_semantic"] > 0).sum()) for s in ("gt", "pred")}
        print(f"{name}: labelled voxels GT {sizes['gt']}, prediction {sizes['pred']}")
        compare(name, frame | ({} if frustum is None else {"frustum_mask": frustum}), args)


if __name__ == "__main__":
    main()
