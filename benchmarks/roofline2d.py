"""How close a 2D training step runs to this CPU's matrix-multiply peak, per part of the model.

Usage: ``OMP_NUM_THREADS=1 python benchmarks/roofline2d.py [--batch 8] [--steps 3]``.

Counts the floating-point operations of the forward and backward of each part of ``Model2D``
(backbone, semantic and instance branches, depth decoder; ``torch.utils.flop_counter``, which
counts a multiply-add as 2) on a batch at the CPU default (160 x 120, NHWC, 32-true), times
each part's forward + backward in turn, and sets the achieved rate against a float32 matrix
multiply of 1024^3 on the same threads, timed between the parts: what a step could gain from
better kernels alone, at an unchanged model.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

from buol.models import Model2D


def _timed(fn: Callable[[], None], steps: int) -> float:
    """Median seconds of ``fn`` over ``steps`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _flops(fn: Callable[[], None]) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def parts(model: Model2D, image: torch.Tensor) -> dict[str, Callable[[], None]]:
    """Forward + backward of each part on its own; the branches start from detached backbone
    features that require a gradient, so their backward includes the input gradient."""
    features = [f.detach().requires_grad_() for f in model.backbone(image)]

    def backbone() -> None:
        sum(f.float().mean() for f in model.backbone(image)).backward()

    def branch(module: torch.nn.Module, *args) -> Callable[[], None]:
        def run() -> None:
            out = module(features, *args)
            sum(v.float().square().mean() for v in out.values()).backward()

        return run

    return {"backbone": backbone, "semantic": branch(model.semantic),
            "instance": branch(model.instance),
            "depth": branch(model.depth, model.output_size)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args()
    torch.set_flush_denormal(True)  # as buol.pipeline.run does
    torch.manual_seed(0)
    model = Model2D(num_planes=50)
    image = torch.rand(args.batch, 3, 120, 160).contiguous(memory_format=torch.channels_last)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    peaks = []

    def matmul() -> None:
        torch.mm(a, b)

    print(f"batch {args.batch}, 160 x 120, NHWC, float32, threads {torch.get_num_threads()}")
    print("| part | GFLOP fwd + bwd | s | GFLOP/s | share of the step |")
    print("|---|---|---|---|---|")
    rows = {}
    for name, fn in parts(model, image).items():
        peaks.append(2 * 1024**3 / _timed(matmul, args.steps) / 1e9)
        rows[name] = (_flops(fn) / 1e9, _timed(fn, args.steps))
        model.zero_grad(set_to_none=True)
    total = sum(s for _, s in rows.values())
    for name, (gflop, seconds) in rows.items():
        print(f"| {name} | {gflop:.1f} | {seconds:.3f} | {gflop / seconds:.1f} | "
              f"{seconds / total:.0%} |")  # fmt: skip
    gflop = sum(g for g, _ in rows.values())
    peak = statistics.median(peaks)
    print(f"| all | {gflop:.1f} | {total:.3f} | {gflop / total:.1f} | 100% |")
    print(f"float32 matmul 1024^3: {peak:.1f} GFLOP/s (median of {len(peaks)}); the step runs at "
          f"{gflop / total / peak:.0%} of it")  # fmt: skip


if __name__ == "__main__":
    main()
