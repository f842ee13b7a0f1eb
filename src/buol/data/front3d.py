"""File layout and camera of the preprocessed 3D-Front data (Dahnert et al.).

Files of frame ``<scene>/<f>`` in ``<root>/<scene>/``: ``rgb_<f>.png``, ``depth_<f>.exr``
(channel ``Z``, metres), ``segmap_<f>.mapped.npz``, ``geometry_<f>.npz`` (unsigned distance),
``segmentation_<f>.mapped.npz``, ``weighting_<f>.npz``; stored in the canonical orientation.

Intrinsic, first found: ``<root>/<scene>/intrinsic_<f>.npy`` (per frame), ``<root>/intrinsic.txt``
(both 3 x 3 or 4 x 4, valid at the rgb size), ``dataset.json``'s ``intrinsic`` (valid at its
``image_size``), else ``FRONT3D_INTRINSICS`` rescaled to the rgb size.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from buol.data.io import DataError, checked_intrinsics, read_npy
from buol.geometry import FRONT3D_INTRINSICS, Intrinsics


def frame_paths(root: Path, scene: str, name: str) -> dict[str, Path]:
    """Paths of the six files of frame ``<scene>/<name>``."""
    folder = root / scene
    return {
        "rgb": folder / f"rgb_{name}.png",
        "depth": folder / f"depth_{name}.exr",
        "segmap": folder / f"segmap_{name}.mapped.npz",
        "geometry": folder / f"geometry_{name}.npz",
        "segmentation": folder / f"segmentation_{name}.mapped.npz",
        "weighting": folder / f"weighting_{name}.npz",
    }


def frame_intrinsic_path(root: Path, scene: str, name: str) -> Path:
    """The optional per-frame intrinsic ``<root>/<scene>/intrinsic_<name>.npy``."""
    return root / scene / f"intrinsic_{name}.npy"


def dataset_intrinsics(
    root: Path,
    width: int,
    height: int,
    json_intrinsic: np.ndarray | None = None,
    json_image_size: tuple[int, int] | None = None,
) -> Intrinsics:
    """The dataset-wide camera at ``width`` x ``height`` (everything but the per-frame file)."""
    text = root / "intrinsic.txt"
    if text.is_file():
        try:
            matrix = np.loadtxt(text, dtype=np.float64, ndmin=2)
        except ValueError as err:
            raise DataError(text, f"cannot parse intrinsic matrix ({err})") from err
        return checked_intrinsics(text, matrix, width, height)
    if json_intrinsic is not None:
        assert json_image_size is not None  # read_dataset_info guarantees it
        k = checked_intrinsics(root / "dataset.json", json_intrinsic, *json_image_size)
        return k.rescale(width, height)
    return FRONT3D_INTRINSICS.rescale(width, height)


def frame_intrinsics(
    root: Path,
    scene: str,
    name: str,
    width: int,
    height: int,
    json_intrinsic: np.ndarray | None = None,
    json_image_size: tuple[int, int] | None = None,
) -> Intrinsics:
    """The camera of one frame at the rgb size (per-frame file first, see the module doc)."""
    path = frame_intrinsic_path(root, scene, name)
    if path.is_file():
        matrix = read_npy(path, dtypes=("float32", "float64"))
        return checked_intrinsics(path, matrix, width, height)
    return dataset_intrinsics(root, width, height, json_intrinsic, json_image_size)


def intrinsic_source(root: Path, scene: str, name: str, json_intrinsic: bool) -> Path | None:
    """The file a frame's camera comes from, in the order above; None for the built-in one."""
    for path, used in (
        (frame_intrinsic_path(root, scene, name), True),
        (root / "intrinsic.txt", True),
        (root / "dataset.json", json_intrinsic),
    ):
        if used and path.is_file():
            return path
    return None
