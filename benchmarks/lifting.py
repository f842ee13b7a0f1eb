"""Lifting at paper scale on the CPU: time and peak memory against writing the output once.

160 x 120 lifting image -> 256^3 grid, 13 classes, 100 planes, batch 1. Each case runs in a fresh
subprocess so that its peak RSS (``ru_maxrss``) is its own. The reference is the time to
allocate the same output tensors with ``torch.zeros`` and fill them once (``fill_``, "write");
the ratio lifting / reference says how far the lifting is from the cost of touching its output.
A second ratio uses ``torch.zeros`` alone, the floor of any dense output.

Inputs are the real 3D-Front sample (GT depth, one-hot GT semantics + noise as logits) when
``../shared/reference-data`` exists, else a synthetic box room.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/lifting.py [--repeats 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from buol.geometry import FRONT3D_INTRINSICS
from buol.models.lifting import Lifting

H, W, C, M = 120, 160, 13, 100
SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "reference-data" / "front3d-sample"
CASES = {
    "occupancy-room": dict(mode="occupancy", far_bound="room"),
    "occupancy-frustum": dict(mode="occupancy", far_bound="frustum"),
    "surface": dict(mode="surface"),
    "instance": dict(mode="instance", assignment="category"),
}


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _inputs(seed: int = 0) -> tuple[dict[str, torch.Tensor], str]:
    gen = torch.Generator().manual_seed(seed)
    if SAMPLE.is_dir():
        from buol.data.io import read_exr_depth

        depth = torch.from_numpy(read_exr_depth(SAMPLE / "depth_0007.exr"))[1::2, 1::2]
        seg = np.load(SAMPLE / "segmap_0007.mapped.npz")["data"][1::2, 1::2]
        labels = torch.from_numpy(seg[..., 0].astype(np.int64))
        instance = torch.from_numpy(seg[..., 1].astype(np.int64)) * (labels < 10)  # things
        source = "3D-Front sample 0007"
    else:
        v = torch.arange(H, dtype=torch.float32)[:, None].expand(H, W)
        depth = torch.where(v > 80, 1.5 + 40.0 / (v - 70), torch.full((H, W), 4.5))
        labels = torch.where(v > 80, 11, 10)
        labels[40:90, 50:110] = 3
        instance = torch.where(labels == 3, 1, 0)
        source = "synthetic box room"
    onehot = torch.nn.functional.one_hot(labels, C).permute(2, 0, 1).float() * 6.0
    inputs = {
        "depth": depth[None, None].float(),
        "semantic2d": (onehot + torch.randn(C, H, W, generator=gen))[None],
        "occupancy2d": torch.randn(1, M, H, W, generator=gen),
        "instance2d": instance[None],
        "instance_class": torch.zeros(1, int(instance.max()) + 1, dtype=torch.int64),
    }
    inputs["instance_class"][0, instance.view(-1)] = labels.view(-1)
    return inputs, source


def _worker(case: str, repeats: int) -> dict:
    inputs, source = _inputs()
    lift = Lifting(**CASES[case])
    k = torch.from_numpy(FRONT3D_INTRINSICS.rescale(W, H).matrix()).float()
    start = time.perf_counter()
    lift.grid(k, W, H)  # fills the projection cache (a per-intrinsic, one-off cost)
    projection_s = time.perf_counter() - start
    needed = {"occupancy": ("semantic2d", "occupancy2d"), "surface": ("semantic2d",),
              "instance": ("instance2d", "instance_class")}[lift.mode]
    args = {name: inputs[name] for name in needed}
    base_mb = _rss_mb()
    times, ref_times, zero_times, peak_mb = [], [], [], None
    # Interleaved so that load from other processes hits lifting and references alike.
    for _ in range(repeats):
        with torch.no_grad():
            start = time.perf_counter()
            out = lift(depth=inputs["depth"], intrinsic=k, **args)
            times.append(time.perf_counter() - start)
        shapes = {key: (tuple(v.shape), v.dtype) for key, v in out.items()}
        lifted = int(out["mask"].sum())
        out_mb = sum(v.numel() * v.element_size() for v in out.values()) / 2**20
        del out
        if peak_mb is None:  # before any reference allocation
            peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        start = time.perf_counter()
        for shape, dtype in shapes.values():
            torch.zeros(shape, dtype=dtype)
        zero_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        for shape, dtype in shapes.values():
            torch.zeros(shape, dtype=dtype).fill_(1)
        ref_times.append(time.perf_counter() - start)
    return {"case": case, "source": source, "lift_s": min(times), "lift_s_all": times,
            "reference_s": min(ref_times), "ratio": min(times) / min(ref_times),
            "zeros_s": min(zero_times), "ratio_zeros": min(times) / min(zero_times),
            "projection_s": projection_s, "lifted_voxels": lifted, "output_mb": out_mb,
            "peak_over_baseline_mb": peak_mb - base_mb, "peak_over_output": (peak_mb - base_mb)
            / out_mb, "threads": torch.get_num_threads()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--case", choices=sorted(CASES), help="run one case in this process")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.case:
        print(json.dumps(_worker(args.case, args.repeats)))
        return
    print(f"{'case':18} {'lift s':>7} {'write s':>7} {'ratio':>6} {'zeros s':>7} {'ratio':>6} "
          f"{'voxels':>9} "
          f"{'out MB':>7} {'peak MB':>8} {'peak/out':>8} {'proj s':>6}")
    for case in CASES:
        cmd = [sys.executable, __file__, "--case", case, "--repeats", str(args.repeats),
               "--threads", str(args.threads)]
        r = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        print(f"{case:18} {r['lift_s']:7.3f} {r['reference_s']:7.3f} {r['ratio']:6.2f} "
              f"{r['zeros_s']:7.3f} {r['ratio_zeros']:6.2f} "
              f"{r['lifted_voxels']:9d} {r['output_mb']:7.0f} {r['peak_over_baseline_mb']:8.0f} "
              f"{r['peak_over_output']:8.2f} {r['projection_s']:6.2f}")
    print(f"inputs: {r['source']}; threads {r['threads']}; best of {args.repeats}")


if __name__ == "__main__":
    main()
