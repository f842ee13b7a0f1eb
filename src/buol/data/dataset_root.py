"""The dataset-wide files under a dataset root: ``dataset.json``, split lists, frustum mask.

Optional ``<root>/dataset.json`` (written by the synthetic benchmark; every key optional)::

    {"image_size": [W, H], "grid_size": G, "voxel_size": s, "intrinsic": [[fx, 0, cx], ...],
     "depth_min": 0.4, "depth_max": 6.0}

``image_size`` / ``grid_size`` are enforced on every frame; ``intrinsic`` (3 x 3, valid at
``image_size``) replaces the built-in 3D-Front camera; ``voxel_size`` and the depth range
(metres) are for the caller that builds the ``FrustumGrid``. Other keys are ignored.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from buol.data.io import DataError, atomic_path, read_npz
from buol.geometry import FrustumGrid


@dataclass(frozen=True)
class DatasetInfo:
    """Contents of ``<root>/dataset.json`` (None = not given); ``intrinsic`` is (3, 3) float64,
    ``depth_min`` / ``depth_max`` the frustum's depth range in metres."""

    image_size: tuple[int, int] | None = None
    grid_size: int | None = None
    voxel_size: float | None = None
    intrinsic: np.ndarray | None = None
    depth_min: float | None = None
    depth_max: float | None = None


def read_dataset_info(root: str | os.PathLike) -> DatasetInfo:
    """Read and validate ``<root>/dataset.json``; an empty ``DatasetInfo`` when absent."""
    path = Path(root) / "dataset.json"
    if not path.is_file():
        return DatasetInfo()
    try:
        raw = json.loads(path.read_text())
        if not isinstance(raw, dict):
            raise ValueError("expected a JSON object")
        size, matrix = raw.get("image_size"), raw.get("intrinsic")
        if size is not None and len(size) != 2:
            raise ValueError(f"image_size must be [W, H], got {size}")
        intrinsic = None if matrix is None else np.asarray(matrix, dtype=np.float64)
        if intrinsic is not None and (intrinsic.shape != (3, 3) or size is None):
            raise ValueError("intrinsic must be 3x3 and needs image_size (where it is valid)")
        scalars = {
            key: None if raw.get(key) is None else kind(raw[key])
            for key, kind in (
                ("grid_size", int),
                ("voxel_size", float),
                ("depth_min", float),
                ("depth_max", float),
            )
        }
        image_size = None if size is None else (int(size[0]), int(size[1]))
        return DatasetInfo(image_size=image_size, intrinsic=intrinsic, **scalars)
    except (OSError, TypeError, ValueError) as err:  # JSONDecodeError is a ValueError
        raise DataError(path, f"invalid dataset description ({err})") from err


def write_dataset_info(root: str | os.PathLike, info: DatasetInfo) -> None:
    """Write ``<root>/dataset.json`` (keys that are None are left out)."""
    fields = {
        **dataclasses.asdict(info),
        "image_size": None if info.image_size is None else list(info.image_size),
        "intrinsic": None if info.intrinsic is None else np.asarray(info.intrinsic).tolist(),
    }
    with atomic_path(Path(root) / "dataset.json") as tmp:
        tmp.write_text(json.dumps({k: v for k, v in fields.items() if v is not None}, indent=1))


def split_frame(frame: str) -> tuple[str, str]:
    """``"<scene>/<frame>[.mapped]"`` -> (scene, frame)."""
    scene, sep, name = frame.strip().removesuffix(".mapped").rpartition("/")
    if not sep or not scene or not name:
        raise ValueError(f"frame {frame!r} is not of the form <scene>/<frame>")
    return scene, name


def split_path(root: str | os.PathLike, split: str) -> Path:
    """``<root>/<split>_list.txt``, else ``<split>_list_3d.txt`` (``val`` also ``validation``)."""
    names = [split] + (["validation"] if split == "val" else [])
    suffixes = ("_list.txt", "_list_3d.txt")
    candidates = [Path(root) / f"{name}{suffix}" for name in names for suffix in suffixes]
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f"no list for split {split!r}: none of {[str(p) for p in candidates]}")


def read_split(root: str | os.PathLike, split: str) -> list[str]:
    """Frames of a split in file order: lines ``<scene>/<frame>`` (``.mapped`` stripped).

    Raises:
        FileNotFoundError: no list file for the split.
        DataError: the list is empty or a line is not ``<scene>/<frame>``.
    """
    path = split_path(root, split)
    frames = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip():
            try:
                frames.append("/".join(split_frame(line)))
            except ValueError as err:
                raise DataError(path, f"line {number}: {err}") from err
    if not frames:
        raise DataError(path, f"split {split!r} lists no frames")
    return frames


def dataset_frustum_mask(root: str | os.PathLike, grid: FrustumGrid) -> np.ndarray:
    """(G, G, G) bool dataset-wide frustum: ``<root>/frustum_mask.npz`` (key ``mask``) when
    present, else generated with ``grid.frustum_mask()``."""
    path = Path(root) / "frustum_mask.npz"
    if path.is_file():
        return read_npz(path, "mask", shape=grid.shape, dtypes=[np.bool_])
    return grid.frustum_mask().numpy()
