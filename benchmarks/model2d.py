"""Training-step time of the 2D model + losses at the CPU default: NHWC against NCHW, 32-true
against bf16-mixed autocast, or the default depth decoder against one twice as wide.

Usage: ``python benchmarks/model2d.py [--batch 8] [--steps 4] [--fp32]
[--compare layout|precision|depth-width]``. Both arms are timed in one process, alternating
step by step, so machine noise hits both alike; the ratio is the figure to quote
(``Model2D(channels_last=...)``, default True; ``--compare precision``: NHWC in float32 and
under bfloat16 autocast, what ``trainer.precision`` picks between, ``buol.precision``;
``--compare depth-width``: a lever on the depth error, ``docs/depth2d.md``).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from buol.models import Loss2D, Model2D


def batch_of(size: int, image_size: tuple[int, int], planes: int) -> dict[str, torch.Tensor]:
    """Random targets with the shapes of a real batch (docs/design.md)."""
    g = torch.Generator().manual_seed(0)
    w, h = image_size[0] // 2, image_size[1] // 2
    return {
        "image": torch.rand(size, 3, image_size[1], image_size[0], generator=g),
        "semantic2d": torch.randint(0, 13, (size, h, w), generator=g),
        "semantic_weight2d": torch.ones(size, h, w),
        "center2d": torch.rand(size, 1, h, w, generator=g),
        "center_weight2d": torch.ones(size, h, w),
        "offset2d": torch.randn(size, 2, h, w, generator=g),
        "offset_weight2d": torch.ones(size, h, w),
        "depth": 0.5 + 3 * torch.rand(size, h, w, generator=g),
        "occupancy2d": (torch.rand(size, planes, h, w, generator=g) > 0.5).float(),
        "occupancy2d_weight": torch.ones(size, planes, h, w),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--fp32", action="store_true", help="no bf16 autocast (layout arms)")
    parser.add_argument("--compare", default="layout",
                        choices=("layout", "precision", "depth-width"))  # fmt: skip
    args = parser.parse_args()
    torch.set_flush_denormal(True)  # as buol.pipeline.run does
    torch.manual_seed(0)
    widths = {}  # --compare depth-width: the depth decoder at twice the CPU default's widths
    if args.compare == "layout":
        arms = {"NHWC": (True, not args.fp32), "NCHW": (False, not args.fp32)}
    elif args.compare == "precision":
        arms = {"32-true": (True, False), "bf16-mixed": (True, True)}
    else:
        arms = {"default": (True, not args.fp32), "depth x2": (True, not args.fp32)}
        widths = {"depth x2": {"depth_decoder": (128, 64, 32, 16, 16), "depth_mff": 8,
                               "depth_head": 16, "depth_mff_project": 16}}  # fmt: skip
    models = {k: Model2D(num_planes=50, channels_last=nhwc, **widths.get(k, {}))
              for k, (nhwc, _) in arms.items()}  # fmt: skip
    batch = batch_of(args.batch, (160, 120), 50)
    loss_fn = Loss2D()
    optimizers = {k: torch.optim.Adam(m.parameters(), lr=1e-4) for k, m in models.items()}

    def step(name: str) -> float:
        start = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=arms[name][1]):
            loss = sum(loss_fn(models[name](batch["image"]), batch).values())
        loss.backward()
        optimizers[name].step()
        optimizers[name].zero_grad(set_to_none=True)
        return time.perf_counter() - start

    times: dict[str, list[float]] = {name: [] for name in models}
    for i in range(args.steps + 1):
        for name in models:
            seconds = step(name)
            if i:  # step 0 warms up the allocator and the oneDNN kernels
                times[name].append(seconds)
    med = {name: statistics.median(t) for name, t in times.items()}
    print(f"batch {args.batch}, 160 x 120, threads {torch.get_num_threads()}, arms (channels_last, "
          f"bf16 autocast): {arms}")  # fmt: skip
    for name, seconds in med.items():
        print(f"{name}: {seconds:.3f} s per training step (median of {args.steps})")
    slow, fast = list(med)[::-1]
    print(f"{slow} / {fast}: {med[slow] / med[fast]:.2f}x")


if __name__ == "__main__":
    main()
