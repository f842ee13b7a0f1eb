"""Score a folder of saved predictions against a dataset split with PRQ (``docs/prq.md``).

    python -m buol.evaluate --data-root ROOT --split val --predictions DIR
        [--dataset front3d|matterport] [--protocol buol|dahnert] [--thickening shifted]
        [--matching greedy] [--missing error|skip|empty] [--limit N] [--workers 0]
        [--device cpu] [--json FILE] [--gt reference|training]

Predictions: one ``DIR/<scene>/<frame>.npz`` per frame (``np.savez``, no pickle) with keys
``semantic`` (G, G, G) integer categories, ``instance`` (G, G, G) integer ids (0 for stuff and
free space, thing ids unique within the frame) and optional ``geometry`` (G, G, G) float unsigned
distance field in voxels (without it every labelled voxel counts as surface), in the orientation
of the loaded ground truth (``buol.data.readers``: 3D-Front as stored, Matterport flipped on
axes 0 and 1).

The ground truth of a frame follows the protocol's loader: GT instances filtered on the 2D
segmentation (``filter_instances``: Dahnert > 200 pixels and at most 15, BUOL every visible
thing; dropped instances get id 0), BUOL's stuff segments only for stuff classes present in the
2D segmentation (never the ceiling on 3D-Front), and the frustum mask of the dataset
(3D-Front: ``frustum_mask.npz``, for BUOL AND the projection rule; Matterport: the frame's).

``--gt training`` scores against the ground truth of the test loop of ``train.py`` instead
(``buol.data.targets.build_sample``: the 3D stuff labels as loaded, instances filtered with the
protocol's rule and dropped when they vanish at the lifting resolution, the frustum mask AND
the projection rule for both datasets), so that saved predictions of a run reproduce its
``test_metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from buol.classes import class_table
from buol.data.dataset import frame_grid
from buol.data.dataset_root import dataset_frustum_mask, read_dataset_info, read_split
from buol.data.io import original_message, read_npz
from buol.data.readers import RawFrame, read_frame
from buol.data.targets import build_sample
from buol.data.targets2d import filter_instances, renumber
from buol.geometry import FrustumGrid
from buol.metrics import PanopticReconstructionQuality, PRQProtocol
from buol.report import format_table

INT_DTYPES = ("uint8", "uint16", "uint32", "int8", "int16", "int32", "int64")
FLOAT_DTYPES = ("float32", "float64")
MISSING = ("error", "skip", "empty")
GT_RULES = ("reference", "training")
LIFTING_DOWNSAMPLE = 2  # the frustum rule is evaluated at the lifting resolution (image / 2)


def read_prediction(path: Path, shape: tuple[int, ...]) -> dict[str, torch.Tensor]:
    """The metric's prediction inputs from one prediction file (format: module docstring).

    Raises:
        FileNotFoundError: the file is missing.
        DataError: corrupt file, missing key, wrong shape or dtype (the message names both).
    """
    out = {
        "pred_semantic": read_npz(path, "semantic", shape=shape, dtypes=INT_DTYPES),
        "pred_instance": read_npz(path, "instance", shape=shape, dtypes=INT_DTYPES),
    }
    with np.load(path, allow_pickle=False) as archive:
        has_geometry = "geometry" in archive.files
    if has_geometry:
        out["pred_distance"] = read_npz(path, "geometry", shape=shape, dtypes=FLOAT_DTYPES)
    return {
        k: torch.from_numpy(v if k == "pred_distance" else v.astype(np.int64))
        for k, v in out.items()
    }


def ground_truth(
    raw: RawFrame,
    rules: PRQProtocol,
    dataset: str,
    *,
    grid: FrustumGrid,
    dataset_mask: np.ndarray | None,
) -> dict[str, torch.Tensor]:
    """The metric's GT inputs of one frame under the protocol's loader rules (module docstring)."""
    things = class_table(dataset).things
    kept = filter_instances(raw.semantic2d, raw.instance2d, rule=rules.segments, things=things)
    instance = renumber(kept.ids, torch.from_numpy(raw.instance3d.astype(np.int64)))
    semantic = torch.from_numpy(raw.semantic3d.astype(np.int64))
    if rules.segments == "buol":
        visible = set(np.unique(raw.semantic2d).tolist()) & set(class_table(dataset).stuff)
        for category in set(rules.class_table.stuff) - visible:
            semantic[semantic == category] = 0
    if raw.frustum_mask is not None:
        frustum = torch.from_numpy(raw.frustum_mask)
    else:
        frustum = torch.from_numpy(dataset_mask)
        if rules.segments == "buol":
            frustum = frustum & grid.frustum_mask()
    return {
        "gt_semantic": semantic,
        "gt_instance": instance,
        "gt_distance": torch.from_numpy(raw.geometry),
        "frustum_mask": frustum,
    }


def training_ground_truth(
    raw: RawFrame,
    rules: PRQProtocol,
    dataset: str,
    *,
    grid: FrustumGrid,
    dataset_mask: np.ndarray | None,
) -> dict[str, torch.Tensor]:
    """The metric's GT inputs as ``Stage3D``'s test loop gets them (module docstring)."""
    sample = build_sample(
        raw, grid, dataset_mask=None if raw.frustum_mask is not None else dataset_mask,
        instance_rule=rules.segments, downsample=LIFTING_DOWNSAMPLE,
        class_table=class_table(dataset),
    )  # fmt: skip
    return {
        "gt_semantic": sample["semantic3d"],
        "gt_instance": sample["instance3d"],
        "gt_distance": sample["geometry"],
        "frustum_mask": sample["frustum_mask"],
    }


class _Frames(Dataset):
    """GT and prediction inputs of each frame of a split (None for a skipped frame)."""

    def __init__(
        self,
        root: Path,
        frames: list[str],
        predictions: Path,
        *,
        rules: PRQProtocol,
        dataset: str,
        missing: str,
        gt: str = "reference",
    ) -> None:
        self.root, self.frames, self.predictions = root, frames, predictions
        self.rules, self.dataset, self.missing, self.gt = rules, dataset, missing, gt
        info = read_dataset_info(root)
        self.voxel_size = info.voxel_size
        self.depth_range = (info.depth_min or 0.4, info.depth_max or 6.0)
        self._mask: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor] | None:
        frame = self.frames[index]
        path = self.predictions / f"{frame}.npz"
        if not path.is_file() and self.missing == "skip":
            return None
        raw = read_frame(self.root, frame, self.dataset)
        grid = self._grid(raw)
        if raw.frustum_mask is None and self._mask is None:
            self._mask = dataset_frustum_mask(self.root, grid)
        if self.gt == "training":
            inputs = training_ground_truth(raw, self.rules, self.dataset, grid=grid,
                                           dataset_mask=self._mask)  # fmt: skip
        else:
            inputs = ground_truth(raw, self.rules, self.dataset, grid=grid, dataset_mask=self._mask)
        shape = tuple(inputs["gt_semantic"].shape)
        if path.is_file() or self.missing == "error":
            return inputs | read_prediction(path, shape)
        empty = torch.zeros(shape, dtype=torch.int64)  # missing = "empty": all GT unmatched
        return inputs | {"pred_semantic": empty, "pred_instance": empty}

    def _grid(self, raw: RawFrame) -> FrustumGrid:
        g = raw.semantic3d.shape[0]
        height, width = raw.rgb.shape[:2]
        camera = raw.intrinsics.rescale(width // LIFTING_DOWNSAMPLE, height // LIFTING_DOWNSAMPLE)
        voxel = self.voxel_size or 0.03 * 256 / g  # the 7.68 m cube of the reference data
        params = (("grid_size", g), ("voxel_size", voxel), ("depth_min", self.depth_range[0]),
                  ("depth_max", self.depth_range[1]))  # fmt: skip
        return frame_grid(camera, params)


def evaluate(
    data_root: str | os.PathLike,
    split: str,
    predictions: str | os.PathLike,
    *,
    dataset: str = "front3d",
    protocol: str = "buol",
    thickening: str = "shifted",
    matching: str = "greedy",
    missing: str = "error",
    limit: int | None = None,
    workers: int = 0,
    device: str = "cpu",
    gt: str = "reference",
) -> tuple[dict[str, float], int]:
    """PRQ of saved predictions over a split; returns (metric dict in percent, frames scored).

    Raises:
        FileNotFoundError / DataError: a GT or prediction file is missing (with ``missing`` =
            ``"error"``) or malformed; the message names the file.
        ValueError: bad arguments or prediction contents (the message names the key).
    """
    if missing not in MISSING:
        raise ValueError(f"missing must be one of {MISSING}, got {missing!r}")
    if gt not in GT_RULES:
        raise ValueError(f"gt must be one of {GT_RULES}, got {gt!r}")
    root, predictions = Path(data_root), Path(predictions)
    if not predictions.is_dir():
        raise FileNotFoundError(f"{predictions}: predictions folder not found")
    if limit is not None and limit < 1:
        raise ValueError(f"limit must be >= 1 or None, got {limit}")
    frames = read_split(root, split)[:limit]
    metric = PanopticReconstructionQuality(
        protocol, dataset, thickening=thickening, matching=matching
    ).to(device)
    source = _Frames(
        root, frames, predictions, rules=metric.protocol, dataset=dataset, missing=missing, gt=gt
    )
    loader = DataLoader(source, batch_size=None, num_workers=workers, collate_fn=_same)
    scored = 0
    for frame, inputs in zip(frames, loader):
        if inputs is None:
            continue
        try:
            metric.update(**{k: v.to(device) for k, v in inputs.items()})
        except ValueError as err:
            raise ValueError(f"frame {frame} ({predictions / frame}.npz): {err}") from err
        scored += 1
    return metric.compute(), scored


def _same(item):
    return item


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Score saved predictions with PRQ.")
    parser.add_argument("--data-root", required=True, type=Path)
    parser.add_argument("--split", default="val")
    parser.add_argument("--predictions", required=True, type=Path)
    parser.add_argument("--dataset", default="front3d", choices=("front3d", "matterport"))
    parser.add_argument("--protocol", default="buol", choices=("buol", "dahnert"))
    parser.add_argument("--thickening", default="shifted", choices=("shifted", "centred", "none"))
    parser.add_argument("--matching", default="greedy", choices=("greedy", "optimal"))
    parser.add_argument(
        "--missing", default="error", choices=MISSING, help="no prediction file: fail/skip/empty"
    )
    parser.add_argument("--limit", type=int, default=None, help="first N frames of the split")
    parser.add_argument("--workers", type=int, default=0, help="frame-loading processes")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, default=None, help="also write the metrics here")
    parser.add_argument(
        "--gt", default="reference", choices=GT_RULES,
        help="reference: the evaluators' GT rules; training: the GT of train.py's test loop",
    )  # fmt: skip
    args = parser.parse_args(argv)
    try:
        metrics, scored = evaluate(
            args.data_root, args.split, args.predictions, dataset=args.dataset,
            protocol=args.protocol, thickening=args.thickening, matching=args.matching,
            missing=args.missing, limit=args.limit, workers=args.workers, device=args.device,
            gt=args.gt,
        )  # fmt: skip
    except (OSError, ValueError) as err:  # one line naming the file, also from a worker
        print(f"error: {original_message(str(err))}", file=sys.stderr)
        return 1
    print(
        f"PRQ ({args.protocol} protocol, {args.dataset}, split {args.split}, {scored} frames, "
        f"thickening {args.thickening}, matching {args.matching}, GT rules {args.gt})\n"
    )
    print(format_table(metrics))
    if args.json is not None:
        settings = {k: str(v) for k, v in vars(args).items() if k != "json"}
        args.json.write_text(json.dumps({**settings, "frames": scored, "metrics": metrics}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
