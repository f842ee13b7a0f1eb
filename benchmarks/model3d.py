"""Forward + backward time and peak memory of the 3D model + losses at the CPU default.

Usage: ``OMP_NUM_THREADS=2 python benchmarks/model3d.py [--grid 64] [--batch 4] [--bf16]
[--ncdhw]`` (``--ncdhw``: the default memory layout instead of ``channels_last_3d``).
Prints seconds per sample (median over timed steps after one warm-up step; wall clock and
process CPU time), the dense eval pass, the peak resident memory of the process, and the
parameter counts of the CPU default and the paper-scale widths. On a shared machine the wall
clock depends on the other processes; the CPU time much less so. With more busy processes than
cores, two OpenMP threads spin-wait and burn several times the CPU of one thread unless
``OMP_WAIT_POLICY=PASSIVE`` is set.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import numpy as np
import torch
from scipy import ndimage

from buol.geometry import FRONT3D_INTRINSICS, scaled_grid
from buol.models.losses3d import Loss3D
from buol.models.model3d import FUSION_KEYS, PAPER_SCALE, Model3D


def synthetic_sample(batch: int, grid: int, fusion: str) -> tuple[dict, dict]:
    """A box room in the 3D-Front frustum: back wall, floor and a box, realistic mask densities.

    Dense convolutions cost the same whatever the content, but the losses gather at W and
    W ∩ O, so their sizes should be those of a real frame: the lifted band runs along the depth
    axis from one voxel in front of the first surface to one behind the wall (BUOL's band).
    """
    frustum = scaled_grid(FRONT3D_INTRINSICS.rescale(160, 120), grid).frustum_mask().numpy()
    i, j, k = np.meshgrid(*(np.arange(grid),) * 3, indexing="ij")
    wall, floor = k == int(0.7 * grid), j == int(0.75 * grid)
    box = (abs(i - grid // 2) <= grid // 8) & (abs(j - 0.65 * grid) <= grid // 10)
    box &= abs(k - 0.45 * grid) <= grid // 8
    shell = box & ~ndimage.binary_erosion(box)
    surface = frustum & (wall | floor | shell)
    tdf = np.minimum(ndimage.distance_transform_edt(~surface), 3.0).astype(np.float32)
    first = np.where(surface.any(2), surface.argmax(2), grid)[..., None]
    band = frustum & (k >= first - 1) & (k <= int(0.7 * grid) + 1)
    semantic = np.where(surface, np.select([shell, floor], [3, 11], 10), 0)
    occupied = tdf < 3
    thing = occupied & box

    g = torch.Generator().manual_seed(0)
    shape = (batch, grid, grid, grid)

    def stack(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x)).expand(batch, *x.shape).clone()

    lifted = {
        "semantic": torch.rand(batch, 13, *shape[1:], generator=g).softmax(1),
        "occupancy": torch.rand(batch, 1, *shape[1:], generator=g),
        "depth_code": torch.randn(batch, 2, *shape[1:], generator=g),
        "mask": stack(band),
    }
    lifted = {key: v * lifted["mask"][:, None] if v.dim() == 5 else v for key, v in lifted.items()}
    lifted = {key: v for key, v in lifted.items() if key in FUSION_KEYS[fusion] or key == "mask"}
    targets = {
        "geometry": stack(tdf),
        "occupancy3d": stack(occupied),
        "semantic3d": stack(semantic.astype(np.int64)),
        "weighting3d": stack(np.where(surface, 5.0, 1.0).astype(np.float32)),
        "offset3d": torch.randn(batch, 3, *shape[1:], generator=g) * stack(thing)[:, None],
        "offset3d_weight": stack(thing.astype(np.float32)),
        "frustum_mask": stack(frustum),
    }
    return lifted, targets


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def timed(fn, steps: int) -> tuple[list[float], list[float]]:
    """Wall and process-CPU seconds of ``steps`` calls after one warm-up call."""
    walls, cpus = [], []
    for step in range(steps + 1):
        wall, cpu = time.perf_counter(), time.process_time()
        fn()
        if step:  # step 0 warms up the allocator and the oneDNN kernels
            walls.append(time.perf_counter() - wall)
            cpus.append(time.process_time() - cpu)
    return walls, cpus


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=64)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--fusion", default="hadamard", choices=sorted(FUSION_KEYS))
    parser.add_argument("--bf16", action="store_true", help="CPU autocast (Lightning bf16-mixed)")
    parser.add_argument("--ncdhw", action="store_true", help="Model3D(channels_last=False)")
    args = parser.parse_args()
    torch.set_flush_denormal(True)  # as buol.pipeline.run does

    model = Model3D(fusion=args.fusion, channels_last=not args.ncdhw)
    loss_fn = Loss3D()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    lifted, targets = synthetic_sample(args.batch, args.grid, args.fusion)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16)

    def train_step() -> None:
        with autocast:
            outputs = model(lifted)  # training mode: stride-2 outputs, sampled by the loss
            loss = sum(loss_fn(outputs, targets, lifted["mask"]).values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def eval_step() -> None:
        with torch.no_grad(), autocast:
            loss_fn(model(lifted), targets, lifted["mask"])  # eval mode: dense full grid

    rss_before = peak_rss_mib()
    train_wall, train_cpu = timed(train_step, args.steps)
    model.eval()
    eval_wall, _ = timed(eval_step, args.steps)
    count = sum(p.numel() for p in model.parameters())
    paper = sum(p.numel() for p in Model3D(fusion=args.fusion, **PAPER_SCALE).parameters())
    med = statistics.median
    print(
        f"grid {args.grid}^3, batch {args.batch}, fusion {args.fusion}, bf16 {args.bf16}, "
        f"channels_last {not args.ncdhw}, "
        f"threads {torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f}\n"
        f"train forward+backward+step: {med(train_wall) / args.batch:.3f} s/sample wall, "
        f"{med(train_cpu) / args.batch:.3f} s/sample CPU (medians of {args.steps} steps; "
        f"wall per batch {[round(t, 2) for t in train_wall]})\n"
        f"eval forward (dense) + loss: {med(eval_wall) / args.batch:.3f} s/sample wall\n"
        f"peak RSS: {peak_rss_mib():.0f} MiB (before the first step: {rss_before:.0f} MiB)\n"
        f"parameters: CPU default {count:,}, paper scale {paper:,}"
    )


if __name__ == "__main__":
    main()
