"""Readers of one frame of the preprocessed 3D-Front / Matterport3D data (Dahnert et al. layout).

Everything is returned as numpy in the canonical 3D-Front orientation (axis 0 along -X, axis 1
along -Y, axis 2 along depth; see ``buol.geometry.frustum``): Matterport volumes are flipped on
axes 0 and 1 at load. Sizes come from the arrays (any resolution) and are checked for mutual
consistency and against the sizes the caller or ``dataset.json`` expects.

Optional ``<root>/dataset.json`` (written by the synthetic benchmark; every key optional)::

    {"image_size": [W, H], "grid_size": G, "voxel_size": s, "intrinsic": [[fx, 0, cx], ...]}

``image_size`` / ``grid_size`` are enforced on every frame; ``intrinsic`` (3 x 3, valid at
``image_size``) replaces the built-in 3D-Front camera; ``voxel_size`` (metres) is for the caller
building the ``FrustumGrid``. Other keys are ignored.

3D-Front intrinsic, first found: ``<root>/<scene>/intrinsic_<f>.npy`` (per frame),
``<root>/intrinsic.txt``, ``dataset.json``'s ``intrinsic``, else ``FRONT3D_INTRINSICS``
rescaled to the rgb size. The first two are 3 x 3 or 4 x 4, valid at the rgb size.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from buol.classes import NUM_LOGITS
from buol.data.io import (
    DataError,
    read_exr_depth,
    read_npy,
    read_npz,
    read_png_depth,
    read_rgb,
)
from buol.geometry import FRONT3D_INTRINSICS, FrustumGrid, Intrinsics

DATASETS = ("front3d", "matterport")
INT_DTYPES = ("uint8", "uint16", "uint32", "int16", "int32", "int64")
FLOAT_DTYPES = ("float32", "float64")
MATTERPORT_DEPTH_SCALE = 4000.0  # _d PNG value = metres * 4000


@dataclass
class RawFrame:
    """One frame as stored (no resizing, clipping or filtering), canonical orientation.

    Attributes:
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 z-depth, metres; 0 = invalid.
        semantic2d, instance2d: (H, W) int64 raw category (0..12) and instance ids.
        geometry: (G, G, G) float32 unsigned distance, voxels (abs of Matterport's signed field).
        semantic3d, instance3d: (G, G, G) int64 raw category and instance ids.
        weighting: (G, G, G) float32 per-voxel loss weights.
        intrinsics: camera valid at the rgb size (W, H).
        frustum_mask: (G, G, G) bool per-frame frustum (Matterport), or None (3D-Front: one
            dataset-wide mask, see ``dataset_frustum_mask``).
        frame: ``<scene>/<frame>``.
    """

    rgb: np.ndarray
    depth: np.ndarray
    semantic2d: np.ndarray
    instance2d: np.ndarray
    geometry: np.ndarray
    semantic3d: np.ndarray
    instance3d: np.ndarray
    weighting: np.ndarray
    intrinsics: Intrinsics
    frustum_mask: np.ndarray | None
    frame: str

    @property
    def image_size(self) -> tuple[int, int]:
        """(W, H) of the 2D arrays."""
        return self.rgb.shape[1], self.rgb.shape[0]

    @property
    def grid_size(self) -> int:
        return self.geometry.shape[0]


@dataclass(frozen=True)
class DatasetInfo:
    """Contents of ``<root>/dataset.json`` (None = not given)."""

    image_size: tuple[int, int] | None = None
    grid_size: int | None = None
    voxel_size: float | None = None
    intrinsic: np.ndarray | None = None


def read_dataset_info(root: str | os.PathLike) -> DatasetInfo:
    """Read and validate ``<root>/dataset.json``; an empty ``DatasetInfo`` when absent."""
    path = Path(root) / "dataset.json"
    if not path.is_file():
        return DatasetInfo()
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(path, f"cannot parse JSON ({err})") from err
    if not isinstance(raw, dict):
        raise DataError(path, "expected a JSON object")
    try:
        size = raw.get("image_size")
        image_size = None if size is None else (int(size[0]), int(size[1]))
        if size is not None and len(size) != 2:
            raise ValueError("image_size must be [W, H]")
        grid = raw.get("grid_size")
        voxel = raw.get("voxel_size")
        matrix = raw.get("intrinsic")
        intrinsic = None if matrix is None else np.asarray(matrix, dtype=np.float64)
        if intrinsic is not None and intrinsic.shape != (3, 3):
            raise ValueError(f"intrinsic must be 3x3, got shape {intrinsic.shape}")
        if intrinsic is not None and image_size is None:
            raise ValueError("intrinsic needs image_size (the size it is valid at)")
        info = DatasetInfo(
            image_size=image_size,
            grid_size=None if grid is None else int(grid),
            voxel_size=None if voxel is None else float(voxel),
            intrinsic=intrinsic,
        )
    except (TypeError, ValueError, IndexError) as err:
        raise DataError(path, f"invalid dataset description ({err})") from err
    return info


def split_frame(frame: str) -> tuple[str, str]:
    """``"<scene>/<frame>[.mapped]"`` -> (scene, frame)."""
    frame = frame.strip().removesuffix(".mapped")
    scene, sep, name = frame.rpartition("/")
    if not sep or not scene or not name:
        raise ValueError(f"frame {frame!r} is not of the form <scene>/<frame>")
    return scene, name


def frame_paths(root: str | os.PathLike, frame: str, dataset: str = "front3d") -> dict[str, Path]:
    """The files of one frame: keys rgb, depth, segmap, geometry, segmentation, weighting, plus
    intrinsic for Matterport (3D-Front's optional intrinsic files are not listed)."""
    scene, name = split_frame(frame)
    folder = Path(root) / scene
    if dataset == "front3d":
        return {
            "rgb": folder / f"rgb_{name}.png",
            "depth": folder / f"depth_{name}.exr",
            "segmap": folder / f"segmap_{name}.mapped.npz",
            "geometry": folder / f"geometry_{name}.npz",
            "segmentation": folder / f"segmentation_{name}.mapped.npz",
            "weighting": folder / f"weighting_{name}.npz",
        }
    if dataset == "matterport":
        parts = name.rsplit("_", 2)
        if len(parts) != 3:
            raise ValueError(f"Matterport frame {frame!r} is not <scene>/<id>_<angle>_<rot>")
        image, angle, rot = parts
        stem = folder / image
        return {
            "rgb": Path(f"{stem}_i{angle}_{rot}.jpg"),
            "depth": Path(f"{stem}_d{angle}_{rot}.png"),
            "segmap": Path(f"{stem}_segmap{angle}_{rot}.mapped.npz"),
            "geometry": Path(f"{stem}_geometry{angle}_{rot}.npz"),
            "segmentation": Path(f"{stem}_segmentation{angle}_{rot}.mapped.npz"),
            "weighting": Path(f"{stem}_weighting{angle}_{rot}.npz"),
            "intrinsic": Path(f"{stem}_intrinsics_{angle}.npy"),
        }
    raise ValueError(f"unknown dataset {dataset!r}; expected one of {DATASETS}")


def _labels(path: Path, array: np.ndarray, name: str, semantic: bool) -> np.ndarray:
    """Raw ids -> int64, rejecting negative ids and categories outside 0..12."""
    out = array.astype(np.int64)
    top = NUM_LOGITS - 1 if semantic else np.iinfo(np.int64).max
    if out.size and (out.min() < 0 or out.max() > top):
        bad = np.unique(out[(out < 0) | (out > top)])
        kind = f"category ids outside 0..{top}" if semantic else "negative instance ids"
        raise DataError(path, f"{name} has {kind}: {bad[:10].tolist()}")
    return out


def _flip_xy(volume: np.ndarray) -> np.ndarray:
    """Mirror the last three axes' first two (x, y): Matterport storage -> canonical."""
    return np.ascontiguousarray(np.flip(volume, axis=(-3, -2)))


def _expect(path: Path, what: str, got: tuple, want: tuple | None, source: str) -> None:
    if want is not None and tuple(got) != tuple(want):
        raise DataError(path, f"{what} is {tuple(got)}, but {source} expects {tuple(want)}")


def _front3d_intrinsics(root: Path, paths: dict[str, Path], info: DatasetInfo, size) -> Intrinsics:
    width, height = size
    per_frame = paths["rgb"].with_name(paths["rgb"].name.replace("rgb_", "intrinsic_", 1))
    per_frame = per_frame.with_suffix(".npy")
    if per_frame.is_file():
        matrix = read_npy(per_frame, dtypes=FLOAT_DTYPES)
        return _intrinsics(per_frame, matrix, width, height)
    if (root / "intrinsic.txt").is_file():
        path = root / "intrinsic.txt"
        try:
            matrix = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except ValueError as err:
            raise DataError(path, f"cannot parse intrinsic matrix ({err})") from err
        return _intrinsics(path, matrix, width, height)
    if info.intrinsic is not None:
        return _intrinsics(root / "dataset.json", info.intrinsic, *info.image_size)
    return FRONT3D_INTRINSICS.rescale(width, height)


def _intrinsics(path: Path, matrix: np.ndarray, width: int, height: int) -> Intrinsics:
    try:
        k = Intrinsics.from_matrix(matrix, width, height)
    except ValueError as err:
        raise DataError(path, f"invalid intrinsic ({err})") from err
    if not (0 <= k.cx < width and 0 <= k.cy < height):
        raise DataError(
            path, f"principal point ({k.cx}, {k.cy}) outside the {width}x{height} image"
        )
    return k


def read_frame(
    root: str | os.PathLike,
    frame: str,
    dataset: str = "front3d",
    image_size: tuple[int, int] | None = None,
    grid_size: int | None = None,
) -> RawFrame:
    """Read one frame strictly (see the module docstring for layouts and intrinsics).

    Args:
        root: dataset root holding ``<scene>/`` folders (and optional ``dataset.json``).
        frame: ``<scene>/<frame>``; a trailing ``.mapped`` is stripped.
        dataset: ``"front3d"`` (also the synthetic benchmark) or ``"matterport"``.
        image_size: expected (W, H) of rgb / depth / segmap, or None.
        grid_size: expected G of the volumes, or None.

    Raises:
        FileNotFoundError: a file of the frame is missing.
        DataError: a file is corrupt, has a wrong key, shape, dtype, NaN, an unknown label, or
            disagrees with the other files or the expected sizes.
    """
    root = Path(root)
    paths = frame_paths(root, frame, dataset)
    info = read_dataset_info(root)
    matterport = dataset == "matterport"
    rgb = read_rgb(paths["rgb"])
    height, width = rgb.shape[:2]
    _expect(paths["rgb"], "image size (W, H)", (width, height), image_size, "image_size")
    _expect(paths["rgb"], "image size (W, H)", (width, height), info.image_size, "dataset.json")
    if matterport:
        depth = read_png_depth(paths["depth"], scale=MATTERPORT_DEPTH_SCALE)
    else:
        depth = read_exr_depth(paths["depth"])
    _expect(paths["depth"], "depth shape", depth.shape, (height, width), "the rgb image")
    segmap = read_npz(paths["segmap"], "data", shape=(height, width, None), dtypes=INT_DTYPES)
    if segmap.shape[2] < 2:
        raise DataError(paths["segmap"], f"'data' has {segmap.shape[2]} channels, expected >= 2")

    geometry = read_npz(paths["geometry"], "data", shape=(None, None, None), dtypes=FLOAT_DTYPES)
    g = geometry.shape[0]
    _expect(paths["geometry"], "volume shape", geometry.shape, (g, g, g), "a cubic grid")
    _expect(
        paths["geometry"],
        "grid size",
        (g,),
        None if grid_size is None else (grid_size,),
        "grid_size",
    )
    _expect(
        paths["geometry"],
        "grid size",
        (g,),
        None if info.grid_size is None else (info.grid_size,),
        "dataset.json",
    )
    segmentation = read_npz(paths["segmentation"], "data", shape=(2, g, g, g), dtypes=INT_DTYPES)
    weighting = read_npz(
        paths["weighting"], "data", shape=(g, g, g), dtypes=INT_DTYPES + FLOAT_DTYPES
    )
    if weighting.size and weighting.min() < 0:
        raise DataError(paths["weighting"], f"negative loss weights (min {weighting.min()})")

    frustum = None
    if matterport:
        outside = read_npz(paths["geometry"], "mask", shape=(g, g, g), dtypes=[np.bool_])
        frustum = _flip_xy(~outside)
        geometry = np.abs(_flip_xy(geometry))
        segmentation, weighting = _flip_xy(segmentation), _flip_xy(weighting)
        matrix = read_npy(paths["intrinsic"], dtypes=FLOAT_DTYPES)
        intrinsics = _intrinsics(paths["intrinsic"], matrix, width, height)
    else:
        if geometry.size and geometry.min() < 0:
            raise DataError(
                paths["geometry"], f"unsigned distance field has negative values ({geometry.min()})"
            )
        intrinsics = _front3d_intrinsics(root, paths, info, (width, height))
    return RawFrame(
        rgb=rgb,
        depth=depth,
        semantic2d=_labels(paths["segmap"], segmap[..., 0], "channel 0 (semantic)", True),
        instance2d=_labels(paths["segmap"], segmap[..., 1], "channel 1 (instance)", False),
        geometry=geometry.astype(np.float32, copy=False),
        semantic3d=_labels(paths["segmentation"], segmentation[0], "[0] (semantic)", True),
        instance3d=_labels(paths["segmentation"], segmentation[1], "[1] (instance)", False),
        weighting=weighting.astype(np.float32, copy=False),
        intrinsics=intrinsics,
        frustum_mask=frustum,
        frame="/".join(split_frame(frame)),
    )


def split_path(root: str | os.PathLike, split: str) -> Path:
    """``<root>/<split>_list.txt``, else ``<split>_list_3d.txt`` (``val`` also ``validation``)."""
    names = [split] + (["validation"] if split == "val" else [])
    suffixes = ("_list.txt", "_list_3d.txt")
    candidates = [Path(root) / f"{name}{suffix}" for name in names for suffix in suffixes]
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"no list for split {split!r}: none of {[str(p) for p in candidates]} exists"
    )


def read_split(root: str | os.PathLike, split: str) -> list[str]:
    """Frames of a split, in file order: lines ``<scene>/<frame>`` (``.mapped`` stripped).

    Raises:
        FileNotFoundError: no list file for the split.
        DataError: the list is empty or a line is not ``<scene>/<frame>``.
    """
    path = split_path(root, split)
    frames = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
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
