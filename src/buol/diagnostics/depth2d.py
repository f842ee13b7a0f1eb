"""Where a trained 2D model's depth error comes from: per category, per depth, and how much of it
is one wrong scale per frame.

    python -m buol.diagnostics.depth2d CHECKPOINT [hydra overrides] [--split val] [--limit N]
        [--baseline-frames 200] [--output depth.json]

The frames are those of ``conf/train.yaml`` composed with the overrides (``data.root=...``
picks another dataset root), read as 2D samples. Printed (Markdown): the mean absolute error
over valid pixels (pooled, and as the mean of per-batch means that ``val/depth_abs_m`` logs);
the error left after scaling each frame's prediction by its median ratio ``gt / pred`` (what a
per-frame scale costs) and the spread of that ratio; the error of the training frames'
per-pixel mean depth map (what a model learns from the frame position alone); and per
category and per 1 m depth bin the share of pixels, the mean absolute and signed error, and the
share of the total error.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass, field

import hydra
import torch
from hydra import compose, initialize_config_dir
from torch.utils.data import DataLoader, Subset

from buol.classes import FLOOR, NUM_LOGITS, class_table
from buol.data.io import atomic_path
from buol.diagnostics.scale import CONF
from buol.lit.frozen2d import load_model2d

BINS = 6  # 1 m depth bins, the last one open: [5, inf)


@dataclass
class DepthBreakdown:
    """Summed depth errors over valid pixels (``gt > 0``), per category and per depth bin.

    ``category`` and ``depth_bin`` rows: absolute error, signed error (pred - gt), pixel count,
    absolute error once each frame is scaled by its median ratio gt / pred (what is left of a
    category's error without the one wrong scale per frame);
    per-frame lists: mean absolute error, the median ratio gt / pred, the error after that
    scaling, the mean ground-truth depth and the camera height above the ground-truth floor
    (``camera_height``; NaN without intrinsics or with too little floor).
    """

    category: torch.Tensor = field(
        default_factory=lambda: torch.zeros(4, NUM_LOGITS, dtype=torch.float64)
    )
    depth_bin: torch.Tensor = field(
        default_factory=lambda: torch.zeros(4, BINS, dtype=torch.float64)
    )
    batch_means: list[float] = field(default_factory=list)
    frame_errors: list[float] = field(default_factory=list)
    frame_ratios: list[float] = field(default_factory=list)
    frame_scaled_errors: list[float] = field(default_factory=list)
    frame_depths: list[float] = field(default_factory=list)
    frame_heights: list[float] = field(default_factory=list)

    def update(self, pred: torch.Tensor, gt: torch.Tensor, semantic: torch.Tensor,
               intrinsic: torch.Tensor | None = None) -> None:
        """Add a batch: ``pred``, ``gt`` (B, h, w) float metres (gt 0 = no depth), ``semantic``
        (B, h, w) int64 categories 0..12, ``intrinsic`` (B, 3, 3) at the (h, w) size."""
        valid = gt > 0
        if not valid.any():
            return
        ratios = [
            float((g[v] / p[v].clamp_min(1e-3)).median()) if v.any() else 1.0
            for p, g, v in zip(pred, gt, valid)
        ]
        scaled = pred * torch.tensor(ratios, dtype=pred.dtype).view(-1, 1, 1)
        err = (pred - gt)[valid].double()
        scaled_err = (scaled - gt)[valid].double().abs()
        labels = semantic[valid]
        bins = gt[valid].floor().long().clamp(0, BINS - 1)
        for table, index, size in (
            (self.category, labels, NUM_LOGITS),
            (self.depth_bin, bins, BINS),
        ):
            table[0] += torch.bincount(index, err.abs(), minlength=size)
            table[1] += torch.bincount(index, err, minlength=size)
            table[2] += torch.bincount(index, minlength=size).double()
            table[3] += torch.bincount(index, scaled_err, minlength=size)
        self.batch_means.append(float(err.abs().mean()))
        for b, (p, g, v, ratio) in enumerate(zip(pred, gt, valid, ratios)):
            if not v.any():
                continue
            self.frame_errors.append(float((p[v] - g[v]).abs().mean()))
            self.frame_ratios.append(ratio)
            self.frame_scaled_errors.append(float((scaled[b][v] - g[v]).abs().mean()))
            self.frame_depths.append(float(g[v].double().mean()))
            floor = v & (semantic[b] == FLOOR)
            height = float("nan") if intrinsic is None else camera_height(g, floor, intrinsic[b])
            self.frame_heights.append(height)

    def summary(self, dataset: str = "front3d") -> dict:
        """Plain numbers (metres, shares in %) for printing and JSON."""
        count = self.category[2].sum().item()
        total = self.category[0].sum().item()
        ratios = torch.tensor(self.frame_ratios, dtype=torch.float64)
        names = {c: class_table(dataset).name(c) for c in range(1, NUM_LOGITS)} | {0: "void"}

        def rows(table: torch.Tensor, labels: dict[int, str]) -> list[dict]:
            return [{"name": labels[i], "pixels_pct": 100 * table[2, i].item() / count,
                     "abs_m": table[0, i].item() / table[2, i].item(),
                     "signed_m": table[1, i].item() / table[2, i].item(),
                     "scaled_abs_m": table[3, i].item() / table[2, i].item(),
                     "error_share_pct": 100 * table[0, i].item() / total}
                    for i in labels if table[2, i] > 0]  # fmt: skip

        bins = {i: f"{i}-{i + 1} m" for i in range(BINS - 1)} | {BINS - 1: f">= {BINS - 1} m"}
        return {
            "frames": len(self.frame_errors),
            "abs_m": total / count,
            "abs_batch_mean_m": sum(self.batch_means) / len(self.batch_means),
            "abs_frame_mean_m": sum(self.frame_errors) / len(self.frame_errors),
            "median_scaled_abs_m": sum(self.frame_scaled_errors) / len(self.frame_scaled_errors),
            "ratio_median": ratios.median().item(),
            "ratio_iqr": (ratios.quantile(0.75) - ratios.quantile(0.25)).item(),
            "ratio_p05_p95": (ratios.quantile(0.05).item(), ratios.quantile(0.95).item()),
            "scale_vs_frame_depth": _log_fit(self.frame_depths, self.frame_ratios),
            "scale_vs_camera_height": _log_fit(self.frame_heights, self.frame_ratios),
            "categories": rows(self.category, names),
            "depth_bins": rows(self.depth_bin, bins),
        }


def camera_height(depth: torch.Tensor, floor: torch.Tensor, intrinsic: torch.Tensor,
                  min_pixels: int = 50) -> float:
    """Distance (m) from the camera to the plane fitted (least squares) to the floor pixels.

    Args:
        depth: (h, w) z-depth, metres; floor: (h, w) bool; intrinsic: (3, 3) at (h, w), pixel
            (u, v) seen through (u + 0.5, v + 0.5) as in ``FrustumGrid``.

    Returns:
        The height, or NaN with fewer than ``min_pixels`` floor pixels.
    """
    if int(floor.sum()) < min_pixels:
        return float("nan")
    k = intrinsic.double()
    v, u = torch.nonzero(floor, as_tuple=True)
    z = depth[floor].double()
    x, y = (u + 0.5 - k[0, 2]) * z / k[0, 0], (v + 0.5 - k[1, 2]) * z / k[1, 1]
    points = torch.stack([x, y, z], 1)
    centre = points.mean(0)
    normal = torch.linalg.svd(points - centre, full_matrices=False)[2][-1]
    return float((normal @ centre).abs())


def _log_fit(x: list[float], ratios: list[float]) -> dict:
    """Least-squares line of log(ratio) on log(x) over the frames with a finite x: slope, the
    correlation, and the spread (std) of log(ratio) before and after removing the line."""
    xs, ys = torch.tensor(x, dtype=torch.float64), torch.tensor(ratios, dtype=torch.float64)
    keep = torch.isfinite(xs) & (xs > 0)
    lx, ly = xs[keep].log(), ys[keep].log()
    if lx.numel() < 3 or lx.std() == 0:
        return {"frames": int(keep.sum()), "slope": float("nan"), "corr": float("nan")}
    slope = float(((lx - lx.mean()) * (ly - ly.mean())).sum() / ((lx - lx.mean()) ** 2).sum())
    residual = ly - ly.mean() - slope * (lx - lx.mean())
    return {"frames": int(keep.sum()), "slope": slope,
            "corr": float(torch.corrcoef(torch.stack([lx, ly]))[0, 1]),
            "log_ratio_std": float(ly.std()), "log_ratio_std_after": float(residual.std())}


def mean_depth_map(loader: DataLoader) -> torch.Tensor:
    """(h, w) per-pixel mean of the valid ground-truth depth over the loader's frames (0 where
    no frame has depth)."""
    total = count = None
    for batch in loader:
        gt = batch["depth"].double()
        valid = (gt > 0).double()
        total = (gt * valid).sum(0) if total is None else total + (gt * valid).sum(0)
        count = valid.sum(0) if count is None else count + valid.sum(0)
    return (total / count.clamp_min(1)).float()


def format_markdown(model: dict, baseline: dict) -> str:
    """The printed report of ``summary()`` for the model and for the mean-depth-map baseline."""
    lines = [
        f"frames: {model['frames']}",
        "",
        "| depth error (m) | model | mean depth map of the training frames |",
        "|---|---|---|",
    ]
    labels = {"abs_m": "mean over pixels",
              "abs_batch_mean_m": "mean of batch means (val/depth_abs_m)",
              "median_scaled_abs_m": "each frame scaled by its median gt / pred"}  # fmt: skip
    for key, label in labels.items():
        lines.append(f"| {label} | {model[key]:.3f} | {baseline[key]:.3f} |")
    ratio = [f"{r['ratio_median']:.3f} (IQR {r['ratio_iqr']:.3f}; 5-95 %: "
             f"{r['ratio_p05_p95'][0]:.2f}-{r['ratio_p05_p95'][1]:.2f})" for r in (model, baseline)]
    lines.append(f"| median gt / pred | {ratio[0]} | {ratio[1]} |")
    for key, label in (("scale_vs_frame_depth", "frame's mean gt depth"),
                       ("scale_vs_camera_height", "camera height")):  # fmt: skip
        fit = [r[key] for r in (model, baseline)]
        cells = [f"slope {f['slope']:.2f}, corr {f['corr']:.2f} ({f['frames']} frames)"
                 for f in fit]  # fmt: skip
        lines.append(f"| log(gt / pred) against log({label}) | {cells[0]} | {cells[1]} |")
    for key, title in (("categories", "category"), ("depth_bins", "ground-truth depth")):
        lines += ["", f"| {title} | pixels % | abs error (m) | signed (m) | share of the error % "
                  "| abs, each frame scaled (m) |", "|---|---|---|---|---|---|"]  # fmt: skip
        lines += [f"| {r['name']} | {r['pixels_pct']:.1f} | {r['abs_m']:.3f} "
                  f"| {r['signed_m']:+.3f} | {r['error_share_pct']:.1f} | {r['scaled_abs_m']:.3f} |"
                  for r in model[key]]  # fmt: skip
    return "\n".join(lines)


def _loader(dataset, limit: int | None, batch_size: int) -> DataLoader:
    indices = range(len(dataset) if limit is None else min(limit, len(dataset)))
    keys = ("image", "depth", "semantic2d", "intrinsic")
    return DataLoader(
        Subset(dataset, list(indices)),
        batch_size=batch_size,
        collate_fn=lambda s: {k: torch.stack([x[k] for x in s]) for k in keys},
    )


def run(
    checkpoint: str,
    overrides: Sequence[str] = (),
    *,
    split: str = "val",
    limit: int | None = None,
    baseline_frames: int = 200,
    batch_size: int = 8,
) -> dict:
    """The breakdown of the model in ``checkpoint`` and of the mean-depth-map baseline."""
    model, _ = load_model2d(checkpoint)
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("train", overrides=list(overrides))
    datamodule = hydra.utils.instantiate(cfg.data)
    datamodule.volumes = False
    datamodule.setup("fit")  # the training frames make the baseline whatever the split
    if split == "test":
        datamodule.setup("test")
    if split not in datamodule.datasets:
        raise ValueError(f"--split {split!r}: the data module has {sorted(datamodule.datasets)}")
    train = _loader(datamodule.datasets["train"], baseline_frames, batch_size)
    mean_map = mean_depth_map(train)
    ours, baseline = DepthBreakdown(), DepthBreakdown()
    with torch.no_grad():
        for batch in _loader(datamodule.datasets[split], limit, batch_size):
            gt, semantic = batch["depth"], batch["semantic2d"]
            intrinsic = batch["intrinsic"]
            ours.update(model(batch["image"])["depth"][:, 0], gt, semantic, intrinsic)
            baseline.update(mean_map.expand_as(gt), gt, semantic, intrinsic)
    dataset = str(cfg.data.dataset)
    return {
        "checkpoint": str(checkpoint),
        "split": split,
        "model": ours.summary(dataset),
        "mean_depth_map": baseline.summary(dataset),
    }


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m buol.diagnostics.depth2d", description=__doc__.splitlines()[0]
    )
    parser.add_argument("checkpoint", help="a Stage2D checkpoint (model2d.ckpt)")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of conf/train.yaml")
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
    parser.add_argument("--limit", type=int, default=None, help="first N frames of the split")
    parser.add_argument(
        "--baseline-frames",
        type=int,
        default=200,
        help="training frames averaged into the mean depth map",
    )
    parser.add_argument("--output", help="also write the result as JSON")
    args = parser.parse_intermixed_args(argv)
    for name in ("limit", "baseline_frames"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    result = run(
        args.checkpoint,
        args.overrides,
        split=args.split,
        limit=args.limit,
        baseline_frames=args.baseline_frames,
    )
    if args.output:
        with atomic_path(args.output) as tmp:
            tmp.write_text(json.dumps(result, indent=1))
    print(format_markdown(result["model"], result["mean_depth_map"]))
    return result


if __name__ == "__main__":
    main()
