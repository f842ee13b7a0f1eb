"""Throughput of the synthetic-rooms generator: frames/s end to end and time per stage.

    python benchmarks/synthetic.py [--frames 100] [--workers 1 2] [--image-size 160 120]
                                   [--grid-size 64]

End to end = ``generate_synthetic`` into a temporary folder (worker start-up, rendering,
voxelisation, writing the six files per frame, lists, mask, json and the final rename); besides
wall-clock frames/s it reports the CPU seconds per frame (this process and its workers), which
do not depend on how busy a shared machine is. The stage breakdown (CPU time) runs in this
process on the first frames of the same dataset.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from buol.data.synthetic.frame import try_frame
from buol.data.synthetic.generate import SyntheticParams, _scene, frame_setup, generate_synthetic
from buol.data.synthetic.raycast import raycast
from buol.data.synthetic.scene import sample_camera
from buol.data.synthetic.shading import shade


def _cpu() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def end_to_end(params: dict, workers: int) -> tuple[float, float]:
    """(frames per second, CPU milliseconds per frame) of a generation with ``workers``."""
    with tempfile.TemporaryDirectory() as tmp:
        wall, cpu = time.perf_counter(), _cpu()
        generate_synthetic(Path(tmp) / "bench", workers=workers, progress=False, **params)
        wall, cpu = time.perf_counter() - wall, _cpu() - cpu
    return params["train"] / wall, 1000 * cpu / params["train"]


def stages(params: dict, frames: int) -> dict[str, float]:
    """Mean CPU milliseconds per frame of each stage (single process)."""
    spec = SyntheticParams(**params)
    setup = frame_setup(spec)
    totals = dict.fromkeys(("scene", "raycast", "shade", "frame (raycast+voxelise+shade)"), 0.0)
    for n in range(frames):
        scene_index, index = divmod(n, spec.frames_per_scene)
        t0 = time.process_time()
        _scene.cache_clear()
        scene = _scene(spec, scene_index)
        t1 = time.process_time()
        rng = np.random.default_rng([spec.seed, scene_index, index])
        camera = sample_camera(rng, scene)
        hits = raycast(scene.primitives, camera, setup.intrinsics)
        t2 = time.process_time()
        shade(scene, hits, rng)
        t3 = time.process_time()
        try_frame(scene, camera, rng, setup)
        t4 = time.process_time()
        for key, dt in zip(totals, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            totals[key] += dt
    return {k: 1000 * v / frames for k, v in totals.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--image-size", type=int, nargs=2, default=(160, 120))
    parser.add_argument("--grid-size", type=int, default=64)
    args = parser.parse_args()
    params = dict(train=args.frames, val=0, test=0, image_size=tuple(args.image_size),
                  grid_size=args.grid_size)
    print(f"synthetic rooms, {args.image_size[0]}x{args.image_size[1]} images, "
          f"{args.grid_size}^3 grid, {args.frames} frames, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    for name, ms in stages(params, min(args.frames, 20)).items():
        print(f"  {name:34s} {ms:7.1f} CPU ms/frame")
    for workers in args.workers:
        rate, cpu = end_to_end(params, workers)
        print(f"  end to end, {workers} worker(s): {rate:6.1f} frames/s, {cpu:6.1f} CPU ms/frame")


if __name__ == "__main__":
    main()
