"""Peak training memory per sample of the 3D stage at the paper's widths, against the grid.

Usage: ``OMP_NUM_THREADS=2 python benchmarks/model3d_memory.py [--grids 64 96 128]
[--modes fp32 bf16 bf16_all] [--device cpu|cuda]``.

Each (grid, mode) runs in a fresh process: ``Model3D(**PAPER_SCALE)`` (16.1 M parameters, BUOL's
hadamard stem) + ``Loss3D`` + Adam, one training step at batch 1 on ``benchmarks/model3d.py``'s
box room. The Adam state and the gradients are allocated before the step, so the figure is what
one more sample of a batch costs: the activations kept for backward and the step's temporaries.
On CPU it is the peak resident memory during the step minus the resident memory before it (the
CPU allocator returns large blocks to the system, so this tracks live tensors); on CUDA it is
``max_memory_allocated`` minus ``memory_allocated`` before the step. The lifted input and the
targets of the sample are counted apart (``inputs``): on a GPU they live there too.

Modes: ``fp32`` (``precision=32-true``), ``bf16`` (autocast, ``bf16-mixed``),
``bf16_encoder`` / ``bf16_all`` (bf16 with ``Model3D(checkpointing="encoder" / "all")``).
The last lines fit memory = a + b * voxels per mode (least squares over the measured grids)
and extrapolate to 256^3.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np
import torch

MODES = ("fp32", "bf16", "bf16_encoder", "bf16_all")
GIB = 2**30


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def measure(grid: int, mode: str, device: str) -> dict:
    """One training step at batch 1; returns bytes and seconds (run in a fresh process)."""
    from model3d import synthetic_sample  # benchmarks/model3d.py, the same box room

    from buol.models.losses3d import Loss3D
    from buol.models.model3d import PAPER_SCALE, Model3D

    torch.set_flush_denormal(True)
    dev = torch.device(device)
    checkpointing = mode.split("_")[1] if "_" in mode else "none"
    model = Model3D(fusion="hadamard", **PAPER_SCALE, checkpointing=checkpointing)
    model.to(dev)
    loss_fn = Loss3D()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    lifted, targets = synthetic_sample(1, grid, "hadamard")
    lifted = {k: v.to(dev) for k, v in lifted.items()}
    targets = {k: v.to(dev) for k, v in targets.items()}
    inputs = sum(t.nbytes for t in [*lifted.values(), *targets.values()])
    for p in model.parameters():  # gradients and Adam state exist before the measured step
        p.grad = torch.zeros_like(p)
    optimizer.step()
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=mode != "fp32")

    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
    else:
        before = _rss_bytes()
    start = time.perf_counter()
    with autocast:
        loss = sum(loss_fn(model(lifted), targets, lifted["mask"]).values())
    optimizer.zero_grad(set_to_none=False)
    loss.backward()
    optimizer.step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated()
    else:
        peak = _peak_rss_bytes()
    return {
        "grid": grid,
        "mode": mode,
        "step_bytes": peak - before,
        "input_bytes": inputs,
        "seconds": time.perf_counter() - start,
    }


def fit(rows: list[dict], mode: str, grid: int = 256) -> tuple[float, float] | None:
    """Least-squares a + b * voxels of step_bytes over the grids of ``mode``; (a, prediction)."""
    points = [(r["grid"] ** 3, r["step_bytes"]) for r in rows if r["mode"] == mode]
    if len(points) < 2:
        return None
    x, y = np.array(points, dtype=float).T
    b, a = np.polyfit(x, y, 1)
    return a, a + b * grid**3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grids", type=int, nargs="+", default=[64, 96, 128])
    parser.add_argument("--modes", nargs="+", default=["fp32", "bf16", "bf16_all"], choices=MODES)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--one", nargs=2, metavar=("GRID", "MODE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(int(args.one[0]), args.one[1], args.device)))
        return
    rows = []
    for grid in args.grids:
        for mode in args.modes:
            done = subprocess.run(
                [sys.executable, __file__, "--one", str(grid), mode, "--device", args.device],
                capture_output=True, text=True, check=True,
            )  # fmt: skip
            rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"{grid}^3 {mode}: step {r['step_bytes'] / GIB:.2f} GiB, inputs "
                  f"{r['input_bytes'] / GIB:.2f} GiB, {r['seconds']:.1f} s", flush=True)
    print(f"\ndevice {args.device}, threads {torch.get_num_threads()}, "
          f"load average {os.getloadavg()[0]:.1f}\n")  # fmt: skip
    print("| grid | " + " | ".join(f"{m} (GiB)" for m in args.modes) + " | inputs (GiB) |")
    print("|---" * (len(args.modes) + 2) + "|")
    for grid in args.grids:
        cells = [r for r in rows if r["grid"] == grid]
        step = {r["mode"]: r["step_bytes"] / GIB for r in cells}
        print(f"| {grid}^3 | " + " | ".join(f"{step[m]:.2f}" for m in args.modes)
              + f" | {cells[0]['input_bytes'] / GIB:.2f} |")  # fmt: skip
    inputs256 = rows[0]["input_bytes"] * (256 / rows[0]["grid"]) ** 3
    extrapolated = [fit(rows, m) for m in args.modes]
    if all(extrapolated):
        print("| 256^3 (fit a + b * voxels) | "
              + " | ".join(f"{e[1] / GIB:.2f}" for e in extrapolated)
              + f" | {inputs256 / GIB:.2f} |")  # fmt: skip
        for mode, (a, pred) in zip(args.modes, extrapolated):
            print(f"{mode}: intercept {a / GIB:.2f} GiB, 256^3 step + inputs "
                  f"{(pred + inputs256) / GIB:.2f} GiB per sample")  # fmt: skip


if __name__ == "__main__":
    main()
