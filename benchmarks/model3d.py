"""Forward + backward time and peak memory of the 3D model + losses at the CPU default.

Usage: ``OMP_NUM_THREADS=2 python benchmarks/model3d.py [--grid 64] [--batch 4] [--steps 3]``.
Prints seconds per sample (median over timed steps after one warm-up step), the peak resident
memory of the process, and the parameter counts of the CPU default and the paper-scale widths.
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=64)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--fusion", default="hadamard", choices=sorted(FUSION_KEYS))
    args = parser.parse_args()

    model = Model3D(fusion=args.fusion)
    loss_fn = Loss3D()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    lifted, targets = synthetic_sample(args.batch, args.grid, args.fusion)
    rss_before = peak_rss_mib()
    times = []
    for step in range(args.steps + 1):
        start = time.perf_counter()
        outputs = model(lifted)
        loss = sum(loss_fn(outputs, targets, lifted["mask"]).values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if step:  # step 0 warms up allocator and kernels
            times.append(time.perf_counter() - start)
    per_sample = statistics.median(times) / args.batch
    count = sum(p.numel() for p in model.parameters())
    paper = sum(p.numel() for p in Model3D(fusion=args.fusion, **PAPER_SCALE).parameters())
    print(
        f"grid {args.grid}^3, batch {args.batch}, fusion {args.fusion}, "
        f"threads {torch.get_num_threads()}\n"
        f"forward+backward+step: {per_sample:.3f} s/sample "
        f"(median of {args.steps} steps: {[round(t, 3) for t in times]} s/batch)\n"
        f"peak RSS: {peak_rss_mib():.0f} MiB (before the first step: {rss_before:.0f} MiB)\n"
        f"parameters: CPU default {count:,}, paper scale {paper:,}"
    )


if __name__ == "__main__":
    main()
