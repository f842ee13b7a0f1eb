"""3D network, dense vs sparse backend side by side: training-step time, site counts, memory.

Usage:
    OMP_NUM_THREADS=2 python benchmarks/model3d.py [--variants bu buol] [--batch 8] [--steps 3]
        [--bf16]
    OMP_NUM_THREADS=2 python benchmarks/model3d.py --paper --grid 128 256 [--batch 1]
    OMP_NUM_THREADS=1 python benchmarks/model3d.py --compare paths [--bf16] [--steps 4]
    python benchmarks/model3d.py --compare before-after --before /tmp/wt54 [--steps 5] [--bf16]

Default: a 3D training step (Model3D + Loss3D forward, backward, Adam step) at the CPU default
(64^3, ``conf`` widths) on the first test frames of the default benchmark, lifted from their
ground-truth 2D for each variant; the backends alternate step by step in one process, so a
change of load on the machine hits both. Prints the median step times, the sites per level (per
frame), the activation memory (bytes autograd saves for backward, a property of the network and
not of the allocator) and the peak RSS; the last line is ``speedup <dense / sparse step time>``
of the last variant.

``--compare paths``: the sparse backend's two convolution paths in one training step, one
thread (``sparse3d_conv.use_pairs`` only picks the per-offset path there): "per-offset", the
rule of ``PAIR_MIN_ROWS`` whatever the dtype, against "im2col" everywhere. The arms alternate
step by step on one model (learning rate 0, so both see the same weights); the last line is
``ratio <per-offset / im2col step time>`` of the last variant.

``--compare before-after``: this checkout's CPU-default 3D step against the one of an earlier
checkout (``--before DIR``, a ``git worktree add``), one worker process and thread each,
alternated on the same inputs (``model3d_before_after.py``, which says what it prints).

``--paper``: the paper's widths (``PAPER_SCALE``) at 128^3 / 256^3 on a box room with BUOL's
lifting band (``synthetic_sample``): one training forward + backward per backend (dense only
below 256^3: it takes more than 10 minutes there), its time and activation memory per sample.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time

import numpy as np
import torch
from frames3d import SavedBytes, build, lifted_batch
from scipy import ndimage

from buol.geometry import FRONT3D_INTRINSICS, scaled_grid
from buol.models import sparse3d_conv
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
        "frustum": stack(frustum),
    }
    lifted = {key: v * lifted["mask"][:, None] if v.dim() == 5 else v for key, v in lifted.items()}
    keep = (*FUSION_KEYS[fusion], "mask", "frustum")
    lifted = {key: v for key, v in lifted.items() if key in keep}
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


def train_step(model, loss_fn, optimizer, lifted, targets, autocast) -> int:
    """One optimizer step; returns the activation bytes saved for its backward."""
    with SavedBytes() as saved, autocast:
        outputs = model(lifted)  # training mode: stride-2 outputs, sampled by the loss
        loss = sum(loss_fn(outputs, targets, lifted["mask"]).values())
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return saved.total


def per_frame(counts: dict[str, int], frames: int) -> str:
    return ", ".join(f"{k} {v / frames:,.0f}" for k, v in counts.items())


def default_scale(args) -> None:
    ratio = None
    for variant in args.variants:
        lifted, batch, stage3d = lifted_batch(variant, args.root, args.batch)
        runs = {}
        for backend in ("dense", "sparse"):
            torch.manual_seed(0)
            model, loss_fn = build(stage3d, backend=backend)
            runs[backend] = (model, loss_fn, torch.optim.Adam(model.parameters(), lr=1e-4))
        runs["sparse"][0].load_state_dict(runs["dense"][0].state_dict())
        autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16)
        times, saved = {b: [] for b in runs}, {}
        for step in range(args.steps + 1):  # step 0 warms up both
            for backend, (model, loss_fn, optimizer) in runs.items():
                start = time.perf_counter()
                saved[backend] = train_step(model, loss_fn, optimizer, lifted, batch, autocast)
                if step:
                    times[backend].append(time.perf_counter() - start)
        med = {b: statistics.median(t) for b, t in times.items()}
        counts = runs["sparse"][0].sites(lifted).counts()
        ratio = med["dense"] / med["sparse"]
        print(
            f"{variant}: {args.batch} test frames, grid 64^3, bf16 {args.bf16}, threads "
            f"{torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f}\n"
            f"  sites per frame: lifted {int(lifted['mask'].sum()) / args.batch:,.0f}, "
            f"{per_frame(counts, args.batch)}\n"
            + "".join(
                f"  {b}: {med[b]:.2f} s per step (steps "
                f"{[round(t, 2) for t in times[b]]}), activations "
                f"{saved[b] / 2**20 / args.batch:.0f} MiB per sample\n"
                for b in runs
            )
            + f"  speedup {variant} {ratio:.2f}"
        )
    print(f"peak RSS {peak_rss_mib():.0f} MiB")
    print(f"speedup {ratio:.2f}")


def compare_paths(args) -> None:
    if torch.get_num_threads() > sparse3d_conv.PAIR_MAX_THREADS:
        raise SystemExit(
            f"--compare paths needs OMP_NUM_THREADS={sparse3d_conv.PAIR_MAX_THREADS}"
            f" (use_pairs never picks the per-offset path with more threads)"
        )
    arms = {
        "per-offset": (torch.float32, torch.float64, torch.bfloat16, torch.float16),
        "im2col": (),
    }  # the dtypes sparse3d_conv.PAIR_DTYPES admits in each arm
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16)
    ratio = None
    for variant in args.variants:
        lifted, batch, stage3d = lifted_batch(variant, args.root, args.batch)
        torch.manual_seed(0)
        model, loss_fn = build(stage3d, backend="sparse")
        optimizer = torch.optim.Adam(model.parameters(), lr=0.0)
        times = {arm: [] for arm in arms}
        for step in range(args.steps + 1):  # step 0 warms up both
            for arm, dtypes in arms.items():
                sparse3d_conv.PAIR_DTYPES = dtypes
                start = time.perf_counter()
                train_step(model, loss_fn, optimizer, lifted, batch, autocast)
                if step:
                    times[arm].append(time.perf_counter() - start)
        med = {arm: statistics.median(t) for arm, t in times.items()}
        ratio = med["per-offset"] / med["im2col"]
        print(
            f"{variant}: {args.batch} test frames, bf16 {args.bf16}, one thread, load average "
            f"{os.getloadavg()[0]:.1f}: "
            + ", ".join(
                f"{arm} {med[arm]:.3f} s per step ({[round(t, 2) for t in times[arm]]})"
                for arm in arms
            )
            + f"; per-offset / im2col {ratio:.2f}"
        )
    print(f"ratio {ratio:.2f}")


def paper_scale(args) -> None:
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16)
    for grid in args.grid:
        lifted, targets = synthetic_sample(args.batch, grid, "hadamard")
        loss_fn = Loss3D(mask_kernel=9)
        torch.manual_seed(0)
        reference = Model3D(**PAPER_SCALE)
        backends = ("dense", "sparse") if grid < 256 or args.dense_256 else ("sparse",)
        times = {}
        for backend in backends:
            model = Model3D(**PAPER_SCALE, backend=backend)
            model.load_state_dict(reference.state_dict())
            start = time.perf_counter()
            with SavedBytes() as saved, autocast:
                loss = sum(loss_fn(model(lifted), targets, lifted["mask"]).values())
            forward = time.perf_counter() - start
            loss.backward()
            times[backend] = forward
            print(
                f"{grid}^3 paper widths, {backend}: forward {forward:.1f} s, forward + "
                f"backward {time.perf_counter() - start:.1f} s, activations "
                f"{saved.total / 2**30 / args.batch:.2f} GiB per sample (bf16 {args.bf16})"
            )
            del model, loss, saved
        if backends == ("sparse",):
            print(f"{grid}^3 dense: not run (more than 10 minutes on 2 cores; --dense-256)")
        counts = Model3D(**PAPER_SCALE, backend="sparse").sites(lifted).counts()
        print(
            f"{grid}^3 sites per frame: lifted {int(lifted['mask'].sum()) / args.batch:,.0f} "
            f"({100 * lifted['mask'].float().mean():.2f} % of the grid), "
            f"{per_frame(counts, args.batch)}"
        )
        if "dense" in times:
            print(f"{grid}^3 speedup (forward) {times['dense'] / times['sparse']:.2f}")
    print(f"peak RSS {peak_rss_mib():.0f} MiB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="data/synthetic")
    parser.add_argument("--variants", nargs="+", default=["bu", "buol"])
    parser.add_argument("--batch", type=int, default=None, help="default 8 (paper: 1)")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--bf16", action="store_true", help="CPU autocast (Lightning bf16-mixed)")
    parser.add_argument("--paper", action="store_true", help="paper widths at --grid")
    parser.add_argument("--grid", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--dense-256", action="store_true", help="also run dense at 256^3")
    parser.add_argument(
        "--compare",
        choices=["backends", "paths", "before-after"],
        default="backends",
        help="dense vs sparse (default), the sparse "
        "convolution paths, or this checkout against --before",
    )
    parser.add_argument("--before", help="--compare before-after: the earlier checkout")
    args = parser.parse_args()
    if args.compare == "before-after":
        from model3d_before_after import main as before_after

        sys.argv = [sys.argv[0], "--before", str(args.before), "--root", args.root,
                    "--batch", str(args.batch or 8), "--steps", str(args.steps),
                    *(["--bf16"] if args.bf16 else []), "--variants", *args.variants]  # fmt: skip
        return before_after()
    args.batch = args.batch or (1 if args.paper else 8)
    torch.set_flush_denormal(True)  # as buol.pipeline.run does
    if args.paper:
        paper_scale(args)
    elif args.compare == "paths":
        compare_paths(args)
    else:
        default_scale(args)


if __name__ == "__main__":
    main()
