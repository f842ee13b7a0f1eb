"""Command line: ``python -m buol.data.synthetic --root DIR [--train N ...]`` (``buol-synth``)."""

from __future__ import annotations

import argparse
import time

from buol.data.synthetic.generate import SyntheticParams, ensure_synthetic, generate_synthetic
from buol.data.synthetic.materials import COLOURS


def _parser() -> argparse.ArgumentParser:
    d = SyntheticParams()
    p = argparse.ArgumentParser(
        prog="python -m buol.data.synthetic",
        description="Generate the synthetic-rooms benchmark in the 3D-Front file format.",
    )
    p.add_argument("--root", required=True, help="dataset folder (replaced atomically)")
    p.add_argument("--train", type=int, default=d.train, help="training frames")
    p.add_argument("--val", type=int, default=d.val, help="validation frames")
    p.add_argument("--test", type=int, default=d.test, help="test frames")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--workers", type=int, default=2, help="processes (the output does not vary)")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), default=d.image_size)
    p.add_argument("--grid-size", type=int, default=d.grid_size, help="voxels per axis")
    p.add_argument("--voxel-size", type=float, default=None, help="metres (default 5.76 / G)")
    p.add_argument("--frames-per-scene", type=int, default=d.frames_per_scene)
    p.add_argument("--no-ceiling", action="store_true", help="leave the ceiling out")
    p.add_argument("--wall-thickness", type=float, default=d.wall_thickness, help="metres")
    p.add_argument("--colours", choices=COLOURS, default=d.colours, help="thing colour scheme")
    p.add_argument("--force", action="store_true", help="regenerate even if the dataset matches")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), generate, print a summary; returns 0."""
    args = _parser().parse_args(argv)
    params = dict(
        train=args.train, val=args.val, test=args.test, seed=args.seed,
        image_size=tuple(args.image_size), grid_size=args.grid_size, voxel_size=args.voxel_size,
        frames_per_scene=args.frames_per_scene, ceiling=not args.no_ceiling,
        wall_thickness=args.wall_thickness, colours=args.colours,
    )
    build = generate_synthetic if args.force else ensure_synthetic
    start = time.perf_counter()
    root = build(args.root, workers=args.workers, progress=not args.quiet, **params)
    frames = args.train + args.val + args.test
    print(f"{root}: {frames} frames ready ({time.perf_counter() - start:.1f} s)")
    return 0
