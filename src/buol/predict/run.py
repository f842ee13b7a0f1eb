"""What ``python predict.py`` and ``python eval.py`` do, callable with a composed config."""

from __future__ import annotations

import json
import logging
from itertools import islice
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from buol.classes import class_table
from buol.data.dataset import frame_grid
from buol.export import export_frame
from buol.geometry import Intrinsics
from buol.predict.config import checkpoint_option
from buol.predict.images import InputError, fit_to_model, list_images, load_image, parse_intrinsics
from buol.predict.model import CheckpointError, autocast, infer, load_stage3d
from buol.predict.outputs2d import save_2d
from buol.report import format_table

log = logging.getLogger("buol.predict")
DEFAULT_PRECISION = "${buol.precision:}"  # conf/trainer/default.yaml: the machine's choice


def predict(cfg: DictConfig) -> list[tuple[str, str]]:
    """Predict every image of ``cfg.input`` (file or folder) or, with ``input=data``, every
    frame of ``cfg.split``; write the outputs of each under ``cfg.out``.

    Returns the (input, error) pairs of the inputs that failed (nothing is written for them).
    Raises on a bad checkpoint or option before anything is written.
    """
    torch.set_flush_denormal(True)  # as in training: denormals made the 2D forward 20x slower
    out = Path(cfg.out)
    if cfg.input == "data":
        module = None if cfg.export_gt else load_stage3d(_ckpt(cfg), cfg)
        return _predict_split(cfg, module, out)
    files = list_images(cfg.input)
    if cfg.export_gt:
        raise InputError("export_gt=true exports a dataset's ground truth: use input=data")
    if cfg.intrinsics is None:
        parse_intrinsics(None, 2, 2)  # the error listing the options, before any work
    stems = [f.stem for f in files]
    clashes = sorted({s for s in stems if stems.count(s) > 1})
    if clashes:
        raise InputError(f"input={cfg.input}: several files share the names {clashes}")
    module = load_stage3d(_ckpt(cfg), cfg).to(cfg.device)
    if module.reads_ground_truth:
        raise CheckpointError(
            f"ckpt_path={_ckpt(cfg)} lifts ground-truth 2D (model.stage3d.oracle2d or "
            "depth_error_scale, diagnostics): it predicts dataset frames only (input=data)"
        )
    return _predict_images(cfg, module, files, out)


def evaluate_checkpoint(cfg: DictConfig) -> dict[str, float]:
    """PRQ of a checkpoint on ``cfg.split`` with the metric of its test loop; prints the table,
    writes ``metrics.json`` / ``table.md`` under ``cfg.out`` (and ``.npz`` predictions under
    ``cfg.save_predictions`` when set)."""
    torch.set_flush_denormal(True)
    module = load_stage3d(_ckpt(cfg), cfg)
    metric = module.test_prq
    _predict_split(cfg, module, Path(cfg.save_predictions or cfg.out), metric=metric,
                   write=bool(cfg.save_predictions))  # fmt: skip
    metrics = {f"test/{k}": float(v) for k, v in metric.compute().items()}
    table = format_table(metrics, prefix="test/")
    print(table)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    (out / "table.md").write_text(table + "\n")
    return metrics


def _ckpt(cfg: DictConfig) -> str:
    path = checkpoint_option(cfg)
    if not path:
        raise InputError(
            "ckpt_path=PATH (or its alias ckpt=PATH) is required: a 3D-stage "
            "checkpoint (a run's model3d.ckpt)"
        )
    return path


def _batches(items: list, size: int):
    iterator = iter(items)
    while chunk := list(islice(iterator, size)):
        yield chunk


def _batch_size(cfg: DictConfig) -> int:
    return int(cfg.batch_size or cfg.budget.stage3d.get("batch_size") or cfg.data.batch_size)


def resolve_fit(cfg: DictConfig, module) -> str:
    """``cfg.fit``, or when it is null the default of the weights: ``official`` (demo.py's
    pre-processing) for a released BUOL file, ``crop`` for buol's checkpoints."""
    fit = cfg.get("fit")
    if fit is None:
        return "official" if getattr(module, "official_weights", False) else "crop"
    return str(fit)


def resolve_precision(cfg: DictConfig, module) -> str:
    """``cfg.trainer.precision``; for a released BUOL file left at the machine's default
    (``${buol.precision:}``) ``32-true``, as the official network computes in float32."""
    raw = OmegaConf.to_container(cfg.trainer, resolve=False).get("precision")
    if getattr(module, "official_weights", False) and raw == DEFAULT_PRECISION:
        return "32-true"
    return str(cfg.trainer.precision)


def _predict_images(cfg: DictConfig, module, files: list[Path], out: Path) -> list:
    size = (int(cfg.data.image_size[0]), int(cfg.data.image_size[1]))
    fit = resolve_fit(cfg, module)
    lift = (size[0] // cfg.data.downsample, size[1] // cfg.data.downsample)
    failures, device = [], torch.device(cfg.device)
    chunks = list(_batches(files, _batch_size(cfg)))
    for chunk in tqdm(chunks, desc="predict", unit="batch", disable=None):
        ready = []
        for path in chunk:
            try:
                rgb = load_image(path)
                camera = parse_intrinsics(cfg.intrinsics, rgb.shape[1], rgb.shape[0])
                prepared = fit_to_model(rgb, camera, size, fit=fit)
                lifted_camera = prepared.camera.rescale(*lift)
                k = torch.from_numpy(lifted_camera.matrix()).float()
                grid = module.lifting.grid(k, *lift)  # ValueError: frustum does not fit
                ready.append((path, camera, prepared, k, grid))
            except (InputError, OSError, ValueError) as err:
                failures.append((str(path), str(err)))
                log.error("skipped %s: %s", path, err)
        if not ready:
            continue
        image = torch.stack([torch.from_numpy(r[2].image).permute(2, 0, 1) for r in ready])
        intrinsic = torch.stack([r[3] for r in ready]).to(device)
        with autocast(resolve_precision(cfg, module), device):
            result = infer(module, image.float().div(255).to(device), intrinsic)
        for b, (path, camera, prepared, _, grid) in enumerate(ready):
            meta = {"input": str(path), "checkpoint": _ckpt(cfg), "model": cfg.model.name,
                    "photo_camera": _camera(camera), "fit": fit,
                    "crop_left_top_width_height": list(prepared.crop),
                    "title": cfg.title or f"{path.name}: {cfg.model.name} prediction"}  # fmt: skip
            _export(cfg, out, path.stem, result, b, grid, prepared.image, meta, failures)
    return failures


def _predict_split(cfg: DictConfig, module, out: Path, metric=None, write: bool = True) -> list:
    datamodule = hydra.utils.instantiate(cfg.data)
    datamodule.prepare_data()
    datamodule.setup({"train": "fit", "val": "validate"}.get(cfg.split, "test"))
    dataset = datamodule.datasets[cfg.split]
    source = dataset if cfg.limit is None else Subset(dataset, range(min(cfg.limit, len(dataset))))
    loader = DataLoader(source, batch_size=_batch_size(cfg), shuffle=False,
                        num_workers=cfg.data.num_workers)  # fmt: skip
    failures, device = [], torch.device(cfg.device)
    if module is not None:
        module.to(device)
    for batch in tqdm(loader, desc=f"{cfg.split} split", unit="batch", disable=None):
        h, w = batch["depth"].shape[-2:]
        if module is None:  # export_gt: the targets the 3D stage trains and is tested on
            result = _ground_truth(batch)
        else:
            with autocast(resolve_precision(cfg, module), device):
                inputs = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
                result = infer(module, inputs["image"], inputs["intrinsic"], inputs)
            if metric is not None:  # outside autocast, as in Stage3D._eval_step
                _update(metric, result["frames"], batch, device)
        for b, name in enumerate(batch["frame"]):
            if not write:
                continue
            camera = Intrinsics.from_matrix(batch["intrinsic"][b].double().numpy(), w, h)
            grid = frame_grid(camera, dataset.grid_params)
            image = (batch["image"][b].permute(1, 2, 0) * 255).round().byte().numpy()
            kind = "ground truth" if module is None else f"{cfg.model.name} prediction"
            meta = {"input": f"{dataset.root}/{name}", "split": cfg.split, "source": kind,
                    "checkpoint": None if module is None else _ckpt(cfg),
                    "title": cfg.title or f"{name} ({cfg.split} split): {kind}"}  # fmt: skip
            if module is None:
                meta["labels_2d"] = "2D panoptic GT (lifting resolution)"
            _export(cfg, out, name, result, b, grid, image, meta, failures)
    return failures


def _ground_truth(batch: dict) -> dict:
    frames = [
        {"semantic": s, "instance": i, "geometry": g}
        for s, i, g in zip(batch["semantic3d"], batch["instance3d"], batch["geometry"])
    ]
    pan2d = [_Pan(s, i) for s, i in zip(batch["semantic2d"], batch["instance2d"])]
    return {"frames": frames, "pan2d": pan2d, "depth": batch["depth"]}


class _Pan:  # the two fields of Panoptic2D the exporter reads
    def __init__(self, semantic, instance):
        self.semantic, self.instance = semantic, instance


def _update(metric, frames: list, batch: dict, device) -> None:
    """The metric update of ``Stage3D._eval_step``: the batch's targets as loaded."""
    metric.update(
        torch.stack([f["semantic"] for f in frames]),
        torch.stack([f["instance"] for f in frames]),
        batch["semantic3d"].to(device),
        batch["instance3d"].to(device),
        pred_distance=torch.stack([f["geometry"] for f in frames]),
        gt_distance=batch["geometry"].to(device),
        frustum_mask=batch["frustum_mask"].to(device),
    )


def _export(cfg, out: Path, name: str, result: dict, b: int, grid, image, meta, failures):
    frame, pan = result["frames"][b], result["pan2d"][b]
    try:
        if cfg.get("save_2d") and "out2d" in result:  # NAME_2d.npz: the 2D heads as computed
            save_2d(out, name, result["out2d"], b)
        export_frame(
            out, name, grid=grid, things=class_table(cfg.data.dataset).things, image=image,
            volumes={k: v.cpu().numpy() for k, v in frame.items()},
            panoptic2d=(pan.semantic.cpu().numpy(), pan.instance.cpu().numpy()),
            depth=result["depth"][b].float().cpu().numpy(), meta=meta, level=cfg.level,
            meshes=cfg.meshes, preview=cfg.preview,
        )  # fmt: skip
    except (OSError, ValueError) as err:
        failures.append((name, str(err)))
        log.error("nothing written for %s: %s", name, err)


def _camera(k: Intrinsics) -> dict:
    return {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}


def write_failures(out: Path, failures: list) -> None:
    """``failures.json`` listing the inputs that failed and why (only when some did)."""
    if failures:
        out.mkdir(parents=True, exist_ok=True)
        (out / "failures.json").write_text(json.dumps(
            [{"input": i, "error": e} for i, e in failures], indent=1))  # fmt: skip
