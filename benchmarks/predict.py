"""Seconds per image of predict.py (read, fit, model, export) beside the model forward alone.

Usage: ``python benchmarks/predict.py [--scale default paper] [--threads 2] [--repeats 3]
[--ckpt PATH] [--export gt|prediction] [--backend dense|sparse] [--lift-gt]``.

Per scale, one frame: the first synthetic test frame (default scale, ``data/synthetic``) or the
real 3D-Front sample of ``../shared/reference-data`` (paper scale, ``experiment=front3d_paper``).
The two timings alternate in one process, so their ratio is measured side by side:

- forward: ``buol.predict.model.infer`` on the frame (frozen 2D model, 2D grouping, lifting,
  3D model, 3D grouping), batch 1, under the trainer's autocast;
- per image: what predict.py does for one photo: decode the file, centre-crop / resize and
  rescale the camera, the same forward, and write the five outputs (``export_frame``).

Without ``--ckpt`` the weights are random and reconstruct nothing useful, so by default the
exported volumes are the frame's ground truth (``--export gt``): a stand-in for a good
prediction, whose meshes cost what a real scene's cost. Random weights also lift almost
nothing, so the sparse 3D network has no sites to work on: ``--lift-gt`` lifts the frame's
ground-truth depth, multi-plane occupancy and semantics instead (``model.stage3d.oracle2d``; the
2D model still runs, for the centers and offsets), so the 3D stage costs what it costs on a real
scene. The machine may be shared: quote the ratios, and the absolute times as upper bounds.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT.parent / "shared" / "reference-data"


# What --lift-gt takes from the ground truth: everything the lifting reads, not the centers.
LIFT_GT = "[depth,occupancy2d,semantic2d]"


def build(scale: str, tmp: Path, ckpt: str | None, backend: str | None = None,
          lift_gt: bool = False):  # fmt: skip
    """(config, Stage3D in eval mode, dataset) of one scale."""
    import hydra

    from buol.lit.frozen2d import model_spec
    from buol.predict.model import load_stage3d

    overrides = [f"paths.root_dir={ROOT}", f"out={tmp}/out", "input=unused", "paths.output_dir=x"]
    if backend:
        overrides.append(f"model.stage3d.model.backend={backend}")
    if lift_gt:
        overrides.append(f"model.stage3d.oracle2d={LIFT_GT}")
    if scale == "paper":
        root = tmp / "front3d"
        root.mkdir()
        (root / "scene").symlink_to(REFERENCE / "front3d-sample")
        (root / "frustum_mask.npz").symlink_to(REFERENCE / "frustum_mask.npz")
        (root / "test_list.txt").write_text("scene/0007\n")
        overrides += ["experiment=front3d_paper", f"data.root={root}", "data.num_workers=0"]
    with initialize_config_dir(version_base="1.3", config_dir=str(ROOT / "conf")):
        cfg = compose("predict", overrides=overrides)
    if ckpt:
        module = load_stage3d(ckpt, cfg)
    else:
        spec = model_spec(OmegaConf.to_container(cfg.model.stage2d.model, resolve=True))
        # _partial_: the spec reaches Stage3D as plain data (Hydra would instantiate its target)
        module = hydra.utils.instantiate(cfg.model.stage3d, _partial_=True)(model2d_config=spec)
        module = module.eval()
    datamodule = hydra.utils.instantiate(cfg.data)
    datamodule.setup("test")
    return cfg, module, datamodule.datasets["test"]


def measure(scale: str, args, tmp: Path) -> dict[str, float]:
    from torch.utils.data import default_collate

    from buol.data.dataset import frame_grid
    from buol.data.readers import frame_paths
    from buol.export import export_frame
    from buol.predict.images import fit_to_model, load_image, parse_intrinsics
    from buol.predict.model import autocast, infer

    cfg, module, dataset = build(scale, tmp, args.ckpt, args.backend, args.lift_gt)
    sample = dataset[0]
    # The ground-truth targets the lifting reads with --lift-gt (None: the 2D model's outputs).
    batch = None
    if args.lift_gt:
        batch = default_collate([{k: v for k, v in sample.items() if k != "frame"}])
    photo = frame_paths(dataset.root, dataset.frames[0], dataset.dataset)["rgb"]
    size = tuple(cfg.data.image_size)
    lift = (size[0] // cfg.data.downsample, size[1] // cfg.data.downsample)
    device = torch.device("cpu")

    def forward(image, intrinsic):
        with autocast(cfg.trainer.precision, device):
            return infer(module, image, intrinsic, batch)

    def per_image() -> None:
        rgb = load_image(photo)
        camera = parse_intrinsics("front3d", rgb.shape[1], rgb.shape[0])
        prepared = fit_to_model(rgb, camera, size)
        lifted = prepared.camera.rescale(*lift)
        intrinsic = torch.from_numpy(lifted.matrix()).float()[None]
        image = torch.from_numpy(prepared.image).permute(2, 0, 1)[None].float() / 255
        result = forward(image, intrinsic)
        frame = result["frames"][0]
        if args.export == "gt":
            frame = {"semantic": sample["semantic3d"], "instance": sample["instance3d"],
                     "geometry": sample["geometry"]}  # fmt: skip
        pan = result["pan2d"][0]
        export_frame(
            tmp / "out", f"{scale}", volumes={k: v.numpy() for k, v in frame.items()},
            grid=frame_grid(lifted, dataset.grid_params),
            things=tuple(range(1, 10)), image=prepared.image,
            panoptic2d=(pan.semantic.numpy(), pan.instance.numpy()),
            depth=result["depth"][0].numpy(), meta={},
        )  # fmt: skip

    image, intrinsic = sample["image"][None], sample["intrinsic"][None]
    forward(image, intrinsic)  # warm-up: projection caches, allocator, oneDNN kernels
    times = {"forward": [], "per_image": []}
    for _ in range(args.repeats):
        start = time.perf_counter()
        forward(image, intrinsic)
        times["forward"].append(time.perf_counter() - start)
        start = time.perf_counter()
        per_image()
        times["per_image"].append(time.perf_counter() - start)
    result = {k: statistics.median(v) for k, v in times.items()}
    result["ratio"] = result["per_image"] / result["forward"]
    result["grid"] = cfg.data.grid_size
    with torch.no_grad(), autocast(cfg.trainer.precision, device):
        out2d = module.outputs2d(image, batch)
        lifted = module.lifting(depth=out2d["depth"], intrinsic=intrinsic,
                                semantic2d=out2d["semantic2d"],
                                occupancy2d=out2d.get("occupancy2d"))  # fmt: skip
    result["lifted"] = int(lifted["mask"].sum())
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", nargs="+", default=["default", "paper"],
                        choices=("default", "paper"))  # fmt: skip
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ckpt", default=None, help="a 3D-stage checkpoint (default scale)")
    parser.add_argument("--export", default="gt", choices=("gt", "prediction"))
    parser.add_argument("--backend", default=None, choices=("dense", "sparse"),
                        help="3D network backend (default: the config's)")
    parser.add_argument("--lift-gt", action="store_true",
                        help="lift the frame's ground-truth depth, occupancy and semantics")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    print(f"threads {args.threads}, repeats {args.repeats} (median), export {args.export}, "
          f"weights {args.ckpt or 'random'}, backend {args.backend or 'config'}, "
          f"lifted {'ground truth' if args.lift_gt else 'the 2D outputs'}")  # fmt: skip
    print("| scale | grid | lifted voxels | forward alone (s) | predict.py per image incl. export "
          "(s) | ratio |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for scale in args.scale:
        if scale == "paper" and not (REFERENCE / "front3d-sample").is_dir():
            print(f"| paper | skipped: no {REFERENCE} | | | | |")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            r = measure(scale, args if scale == "default" else _no_ckpt(args), Path(tmp))
        print(f"| {scale} | {r['grid']}^3 | {r['lifted']} | {r['forward']:.2f} | "
              f"{r['per_image']:.2f} | {r['ratio']:.2f} |", flush=True)  # fmt: skip
    return 0


def _no_ckpt(args):
    return argparse.Namespace(**{**vars(args), "ckpt": None})


if __name__ == "__main__":
    sys.exit(main())
