"""GPU smoke test: a few steps of each stage at paper scale, with the paper's configuration.

Usage (a CUDA GPU; about 10 minutes with the frame generation):
    python benchmarks/gpu_smoke.py [--steps 20] [--frames 32] [--out DIR] [--backend sparse]
CPU check at a reduced scale (what CI can run; paper widths, small grid and batches):
    python benchmarks/gpu_smoke.py --grid 32 --image 64 48 --batch-2d 2 --batch-3d 1 --steps 3

Generates synthetic frames at the given scale (default the paper's: 320 x 240 images, 256^3
voxels of 3 cm, 100 planes), composes ``experiment=front3d_paper`` on them (ResNet-50 2D model,
paper-width 3D model with its fitting recipe: batch, ``accumulate_grad_batches``, bf16,
activation checkpointing) and trains ``--steps`` optimizer steps of the 2D stage, then of the
3D stage on the frozen 2D model. Prints per stage: seconds per optimizer step (median after two
warm-up steps, data loading included), samples per second, peak memory (CUDA
``max_memory_allocated``; on CPU the process's peak RSS) and the wall time the paper's schedule
(50k 2D and 40k 3D iterations) would take at that speed on this one device.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path

import hydra
import lightning as L
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from buol.lit.frozen2d import model_spec

CONF = Path(__file__).resolve().parents[1] / "conf"
PAPER_STEPS = {"2d": 50_000, "3d": 40_000}


class StepTimer(L.Callback):
    """Wall time of each optimizer step (data loading included) and the peak memory."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self._last = None

    def on_train_start(self, trainer, module) -> None:
        if torch.cuda.is_available():
            torch.cuda.reset_peak_memory_stats()
        self._last = time.perf_counter()

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        if (batch_idx + 1) % trainer.accumulate_grad_batches:
            return  # not an optimizer step yet
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.times.append(now - self._last)
        self._last = now


def peak_memory_gib() -> float:
    if torch.cuda.is_available():
        return torch.cuda.max_memory_allocated() / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def compose_config(args, root: Path):
    overrides = [
        "experiment=front3d_paper", "data=synthetic", f"data.root={root}",
        "model.stage2d.model.pretrained=null",  # the device machine has no network (ImageNet)
        f"data.image_size=[{args.image[0]},{args.image[1]}]",
        f"data.grid_size={args.grid}", f"data.voxel_size={7.68 / args.grid}",
        f"data.num_planes={args.planes}", f"data.num_workers={args.workers}",
        f"data.synthetic.train={args.frames}", "data.synthetic.val=1", "data.synthetic.test=1",
        f"data.synthetic.workers={args.workers}", f"data.pin_memory={torch.cuda.is_available()}",
    ]  # fmt: skip
    if args.batch_2d:
        overrides.append(f"budget.stage2d.batch_size={args.batch_2d}")
    if args.batch_3d:
        overrides.append(f"budget.stage3d.batch_size={args.batch_3d}")
    if args.backend:
        overrides.append(f"model.stage3d.model.backend={args.backend}")
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("train", overrides=overrides)
    if "default_root" in cfg.data.synthetic:  # a root outside data/ is generated only if named
        cfg.data.synthetic.default_root = str(root)
    return cfg


def run_stage(cfg, stage: str, module, datamodule, steps: int) -> dict:
    budget = OmegaConf.to_container(cfg.budget[f"stage{stage}"], resolve=True)
    datamodule.batch_size = budget["batch_size"]
    accumulate = int(budget.get("accumulate_grad_batches") or 1)
    timer = StepTimer()
    trainer = L.Trainer(
        accelerator="gpu" if torch.cuda.is_available() else "cpu", devices=1,
        precision=cfg.trainer.precision, max_steps=steps, max_epochs=-1,
        accumulate_grad_batches=accumulate, limit_val_batches=0, num_sanity_val_steps=0,
        logger=False, enable_checkpointing=False, enable_progress_bar=False,
        callbacks=[timer], default_root_dir=tempfile.gettempdir(),
    )  # fmt: skip
    trainer.fit(module, datamodule=datamodule)
    step = statistics.median(timer.times[2:] or timer.times)
    samples = budget["batch_size"] * accumulate
    return {
        "stage": stage, "steps": len(timer.times), "batch": budget["batch_size"],
        "accumulate_grad_batches": accumulate, "seconds_per_step": step,
        "samples_per_second": samples / step, "peak_memory_gib": peak_memory_gib(),
        "paper_schedule_hours": PAPER_STEPS[stage] * step / 3600, "trainer": trainer,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=256)
    parser.add_argument("--image", type=int, nargs=2, default=[320, 240], metavar=("W", "H"))
    parser.add_argument("--planes", type=int, default=100)
    parser.add_argument("--steps", type=int, default=20, help="optimizer steps per stage")
    parser.add_argument("--frames", type=int, default=32, help="training frames generated")
    parser.add_argument("--batch-2d", type=int, default=None, help="default: the paper's 32")
    parser.add_argument("--batch-3d", type=int, default=None, help="default: the recipe's")
    parser.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1))
    parser.add_argument("--out", type=Path, default=None, help="data folder (default: temp)")
    parser.add_argument("--backend", default=None, choices=("dense", "sparse"),
                        help="3D network backend (default: the experiment's)")
    args = parser.parse_args()
    torch.set_flush_denormal(True)  # as buol.pipeline.run does
    device = torch.cuda.get_device_name() if torch.cuda.is_available() else "CPU (no CUDA)"
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp) / "synthetic"
        cfg = compose_config(args, root)
        L.seed_everything(cfg.seed)
        start = time.perf_counter()
        datamodule = hydra.utils.instantiate(cfg.data)
        datamodule.prepare_data()
        generated = time.perf_counter() - start

        spec = model_spec(OmegaConf.to_container(cfg.model.stage2d.model, resolve=True))
        module2d = hydra.utils.instantiate(cfg.model.stage2d, model_config=spec)
        datamodule.volumes = False  # as the pipeline: the 2D stage reads no 3D targets
        results = [run_stage(cfg, "2d", module2d, datamodule, args.steps)]
        datamodule.volumes = True
        ckpt = Path(tmp) / "model2d.ckpt"
        results[0].pop("trainer").save_checkpoint(ckpt, weights_only=True)
        del module2d
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        # _partial_: the spec reaches Stage3D as plain data (Hydra would instantiate its target)
        module3d = hydra.utils.instantiate(cfg.model.stage3d, _partial_=True)(
            model2d_checkpoint=str(ckpt), expected_model2d=spec
        )
        results.append(run_stage(cfg, "3d", module3d, datamodule, args.steps))
        results[1].pop("trainer")

    print(f"device: {device}; grid {args.grid}^3, images {args.image[0]} x {args.image[1]}, "
          f"precision {cfg.trainer.precision}, 3D backend {cfg.model.stage3d.model.backend}, "
          f"checkpointing "
          f"{cfg.model.stage3d.model.get('checkpointing', 'none')}; "
          f"{args.frames} frames generated in {generated:.0f} s")  # fmt: skip
    for r in results:
        print(f"{r['stage']}: {r['steps']} steps of batch {r['batch']} x "
              f"{r['accumulate_grad_batches']}: {1 / r['seconds_per_step']:.3g} it/s "
              f"({r['samples_per_second']:.3g} samples/s), peak memory "
              f"{r['peak_memory_gib']:.1f} GiB, paper schedule ({PAPER_STEPS[r['stage']]} it) "
              f"{r['paper_schedule_hours']:.1f} h on this device")  # fmt: skip
    print(json.dumps({"device": device, "grid": args.grid, "results": results}))


if __name__ == "__main__":
    main()
