"""File layout and storage orientation of the preprocessed Matterport3D data (Dahnert et al.).

Files of frame ``<scene>/<id>_<a>_<r>`` in ``<root>/<scene>/``: ``<id>_i<a>_<r>.jpg``,
``<id>_d<a>_<r>.png`` (uint16, metres * 4000), ``<id>_intrinsics_<a>.npy`` (4 x 4 at the rgb
size), ``<id>_segmap<a>_<r>.mapped.npz`` (3 channels, the third unused),
``<id>_geometry<a>_<r>.npz`` (``data``: signed distance; ``mask``: True *outside* the frustum),
``<id>_segmentation<a>_<r>.mapped.npz``, ``<id>_weighting<a>_<r>.npz``. Volumes are stored
mirrored in x and y with respect to 3D-Front; ``flip_xy`` converts both ways.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from buol.geometry import Intrinsics

DEPTH_SCALE = 4000.0  # _d PNG value = metres * 4000


def frame_paths(root: Path, scene: str, name: str) -> dict[str, Path]:
    """Paths of the seven files of frame ``<scene>/<id>_<angle>_<rot>``."""
    parts = name.rsplit("_", 2)
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"Matterport frame {scene}/{name!r} is not <scene>/<id>_<angle>_<rot>")
    image, angle, rot = parts
    stem = str(root / scene / image)
    return {
        "rgb": Path(f"{stem}_i{angle}_{rot}.jpg"),
        "depth": Path(f"{stem}_d{angle}_{rot}.png"),
        "segmap": Path(f"{stem}_segmap{angle}_{rot}.mapped.npz"),
        "geometry": Path(f"{stem}_geometry{angle}_{rot}.npz"),
        "segmentation": Path(f"{stem}_segmentation{angle}_{rot}.mapped.npz"),
        "weighting": Path(f"{stem}_weighting{angle}_{rot}.npz"),
        "intrinsic": Path(f"{stem}_intrinsics_{angle}.npy"),
    }


def flip_xy(volume: np.ndarray) -> np.ndarray:
    """Mirror a (..., G, G, G) volume on its x and y axes (storage <-> canonical; an involution)."""
    return np.ascontiguousarray(np.flip(volume, axis=(-3, -2)))


def intrinsic_matrix(intrinsics: Intrinsics) -> np.ndarray:
    """The (4, 4) float64 matrix of an ``_intrinsics_<a>.npy`` file."""
    matrix = np.eye(4)
    matrix[:3, :3] = intrinsics.matrix()
    return matrix
