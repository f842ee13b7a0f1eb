"""The check before training: every frame a run will read, cheap enough to run every time.

``buol.data.check`` reads every volume in full (about 0.1 s per frame of the default benchmark,
minutes for 3D-Front). Before training, the 2D files of a frame (small) are read in full with
the strict readers, and of each volume only what a truncated or wrong file gets wrong: the zip
directory and the array header (key, shape, dtype), without decompressing the voxels. A bad
file then fails the run before its first step, with every problem named, instead of after the
2D and 3D stages when the test loader reaches it.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path

import numpy as np

from buol.data.check import CheckReport, _split_problems
from buol.data.dataset_root import read_dataset_info
from buol.data.io import DataError
from buol.data.readers import FLOAT_DTYPES, INT_DTYPES, _read_2d, frame_paths

PARALLEL_FROM = 2000  # frames; fewer are checked in this process (no pool start-up)


def npz_header(path: Path, key: str) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of array ``key`` of an ``.npz`` archive, read from its header only."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing file (expected a .npz archive with key {key!r})")
    try:
        with zipfile.ZipFile(path) as archive:
            if f"{key}.npy" not in archive.namelist():
                keys = [n.removesuffix(".npy") for n in archive.namelist()]
                raise DataError(path, f"missing key {key!r}; keys: {keys}")
            with archive.open(f"{key}.npy") as member:
                version = np.lib.format.read_magic(member)
                reader = {(1, 0): np.lib.format.read_array_header_1_0,
                          (2, 0): np.lib.format.read_array_header_2_0}.get(version)  # fmt: skip
                if reader is None:
                    raise DataError(path, f"unsupported .npy version {version} for key {key!r}")
                shape, _, dtype = reader(member)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        if isinstance(err, DataError):
            raise
        raise DataError(path, f"corrupt or truncated .npz ({err})") from err
    return tuple(shape), np.dtype(dtype)


def _volume(path: Path, key: str, shape: tuple, dtypes: Sequence[str]) -> None:
    got, dtype = npz_header(path, key)
    if got != shape:
        raise DataError(path, f"{key!r} has shape {got}, expected {shape}")
    if dtype not in [np.dtype(d) for d in dtypes]:
        raise DataError(path, f"{key!r} has dtype {dtype}, expected one of {list(dtypes)}")


def quick_check_frame(
    root: Path, frame: str, dataset: str, image_size: tuple[int, int], grid_size: int
) -> list[str]:
    """Problems of one frame (each naming its file); [] when it passes."""
    paths = frame_paths(root, frame, dataset)
    try:
        info = read_dataset_info(root)
        _read_2d(paths, dataset, image_size, info)
        g = (grid_size,) * 3
        _volume(paths["geometry"], "data", g, FLOAT_DTYPES)
        if dataset == "matterport":
            _volume(paths["geometry"], "mask", g, ["bool"])
        _volume(paths["segmentation"], "data", (2, *g), INT_DTYPES)
        _volume(paths["weighting"], "data", g, INT_DTYPES + FLOAT_DTYPES)
    except (FileNotFoundError, DataError) as err:
        return [str(err)]
    return []


def quick_check(
    root: str | os.PathLike,
    frames: dict[str, list[str]],
    *,
    dataset: str,
    image_size: tuple[int, int],
    grid_size: int,
    workers: int | None = None,
) -> CheckReport:
    """Check ``frames`` (split -> frames to read) of ``root``.

    Args:
        workers: processes; None = one per CPU (at most 8) from ``PARALLEL_FROM`` frames on.
    """
    root = Path(root)
    report = CheckReport(root=root, frames={s: len(f) for s, f in frames.items()})
    try:
        read_dataset_info(root)
    except DataError as err:  # reported once, not once per frame
        report.problems.append(str(err))
        return report
    unique = list(dict.fromkeys(f for split in frames.values() for f in split))
    task = partial(quick_check_frame, root, dataset=dataset, image_size=tuple(image_size),
                   grid_size=grid_size)  # fmt: skip
    if workers is None:
        workers = min(os.cpu_count() or 1, 8) if len(unique) >= PARALLEL_FROM else 1
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            results = list(pool.map(task, unique, chunksize=64))
    else:
        results = [task(frame) for frame in unique]
    report.checked = len(unique)
    for result in results:
        report.problems += result
    return report


def split_frames(root: Path, splits: Sequence[str], limits: dict) -> tuple[dict, list[str]]:
    """Frames each split will read (its list, cut to ``limits[split]``) and list problems."""
    frames, problems = _split_problems(root, splits)
    cut = {s: f[: limits.get(s)] if limits.get(s) else f for s, f in frames.items()}
    return cut, problems
