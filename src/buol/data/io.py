"""Strict low-level readers and atomic writers for the dataset files.

Every reader either returns an array of the documented shape and dtype or raises an error whose
message starts with the file's path and says what was expected: ``FileNotFoundError`` for a
missing file, ``DataError`` (a ``ValueError``) for anything unreadable or malformed. Nothing is
silently replaced by zeros.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import OpenEXR
from PIL import Image, UnidentifiedImageError

from buol.geometry import Intrinsics

Shape = Sequence[int | None]  # None matches any size along that axis


def original_message(message: str) -> str:
    """The message of an exception raised inside a DataLoader worker.

    torch re-raises it in the main process as ``"Caught X in DataLoader worker process N.\n
    Original Traceback (most recent call last): ...\nX: <message>"``; this returns
    ``<message>`` (one line naming the file), and any other message unchanged.
    """
    if not message.startswith("Caught ") or "\nOriginal Traceback" not in message:
        return message
    last = message.rstrip().rsplit("\n", 1)[-1]
    return last.split(": ", 1)[1] if ": " in last else last


class DataError(ValueError):
    """A dataset file exists but its content is not what the format requires."""

    def __init__(self, path: str | os.PathLike, problem: str | None = None) -> None:
        if problem is None:  # re-raised from a DataLoader worker: one "path: problem" message
            path, _, problem = original_message(str(path)).partition(": ")
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def _require_file(path: str | os.PathLike, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing file (expected {what})")
    return path


def check_array(
    path: str | os.PathLike,
    array: np.ndarray,
    *,
    name: str = "array",
    shape: Shape | None = None,
    dtypes: Sequence[np.dtype | type | str] | None = None,
    finite: bool = True,
) -> np.ndarray:
    """Validate an array read from ``path``; returns it unchanged.

    Args:
        path: the file the array came from (named in the error).
        array: the array.
        name: what the array is (key or channel), for the message.
        shape: expected shape; ``None`` entries match any size.
        dtypes: accepted dtypes (any of them).
        finite: reject NaN / inf in floating arrays.

    Raises:
        DataError: on a wrong rank, shape or dtype, or non-finite values.
    """
    if shape is not None:
        same = all(e is None or e == a for e, a in zip(shape, array.shape))
        if array.ndim != len(shape) or not same:
            want = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ")"
            raise DataError(path, f"{name} has shape {array.shape}, expected {want}")
    if dtypes is not None:
        allowed = [np.dtype(d) for d in dtypes]
        if array.dtype not in allowed:
            raise DataError(
                path, f"{name} has dtype {array.dtype}, expected one of {[str(d) for d in allowed]}"
            )
    if finite and np.issubdtype(array.dtype, np.floating):
        bad = ~np.isfinite(array)
        if bad.any():
            raise DataError(path, f"{name} contains {int(bad.sum())} NaN/inf values")
    return array


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read a colour image (PNG / JPEG) as (H, W, 3) uint8, whatever its channel count.

    Grey, palette and RGBA 8-bit images are converted to RGB (alpha dropped); 16-bit or float
    images are rejected because converting them would clip silently.
    """
    path = _require_file(path, "an 8-bit RGB image")
    try:
        with Image.open(path) as image:
            if image.mode not in {"RGB", "RGBA", "L", "LA", "P", "PA", "CMYK", "YCbCr"}:
                raise DataError(path, f"image mode {image.mode!r} is not an 8-bit colour image")
            rgb = np.asarray(image.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError) as err:
        raise DataError(path, f"cannot decode image ({err})") from err
    return check_array(path, rgb, name="image", shape=(None, None, 3), dtypes=[np.uint8])


def read_exr_depth(path: str | os.PathLike, channel: str = "Z") -> np.ndarray:
    """Read a single-channel OpenEXR depth map as (H, W) float32 metres (must be finite, >= 0)."""
    path = _require_file(path, f"an OpenEXR depth map with channel {channel!r}")
    try:
        with OpenEXR.File(str(path)) as exr:
            channels = exr.channels()
            if channel not in channels:
                raise DataError(path, f"no EXR channel {channel!r}; channels: {sorted(channels)}")
            depth = np.array(channels[channel].pixels)
    except DataError:
        raise
    except Exception as err:  # the bindings raise bare RuntimeErrors on corrupt files
        raise DataError(path, f"cannot read OpenEXR file ({err})") from err
    depth = check_array(path, depth, name=f"channel {channel!r}", shape=(None, None))
    return _check_depth(path, depth.astype(np.float32, copy=False))


def read_png_depth(path: str | os.PathLike, scale: float = 4000.0) -> np.ndarray:
    """Read a 16-bit PNG of metres * ``scale`` as (H, W) float32 metres; 0 = invalid."""
    path = _require_file(path, "a 16-bit depth PNG")
    try:
        with Image.open(path) as image:
            if image.mode not in {"I;16", "I;16B", "I;16L", "I"}:
                raise DataError(path, f"image mode {image.mode!r} is not a 16-bit depth PNG")
            raw = np.asarray(image)
    except (UnidentifiedImageError, OSError, SyntaxError) as err:
        raise DataError(path, f"cannot decode depth PNG ({err})") from err
    check_array(path, raw, name="depth", shape=(None, None))
    if raw.min() < 0 or raw.max() > 65535:
        raise DataError(path, f"depth values {raw.min()}..{raw.max()} outside the 16-bit range")
    return (raw.astype(np.float32) / np.float32(scale)).astype(np.float32)


def _check_depth(path: Path, depth: np.ndarray) -> np.ndarray:
    check_array(path, depth, name="depth")
    if depth.size and depth.min() < 0:
        raise DataError(path, f"depth has negative values (min {depth.min()})")
    return depth


def _load_npy_like(path: Path, loader, what: str):
    try:
        return loader()
    except DataError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as err:
        raise DataError(path, f"cannot read {what} ({type(err).__name__}: {err})") from err


def read_npz(
    path: str | os.PathLike,
    key: str,
    shape: Shape | None = None,
    dtypes: Sequence[np.dtype | type | str] | None = None,
) -> np.ndarray:
    """Read one array of a NumPy ``.npz`` archive (no pickle), validating shape and dtype.

    Args:
        path: the archive.
        key: the array's key (``data``, ``mask``).
        shape: expected shape; ``None`` entries match any size.
        dtypes: accepted dtypes.

    Raises:
        FileNotFoundError: the file is missing.
        DataError: corrupt archive, missing key, wrong shape or dtype, NaN/inf in floats.
    """
    path = _require_file(path, f"a .npz archive with key {key!r}")

    def load() -> np.ndarray:
        if not zipfile.is_zipfile(path):
            raise DataError(path, "not a zip archive (corrupt or truncated .npz)")
        with np.load(path, allow_pickle=False) as archive:
            if key not in archive.files:
                raise DataError(path, f"missing key {key!r}; keys: {archive.files}")
            return archive[key]

    array = _load_npy_like(path, load, ".npz archive")
    return check_array(path, array, name=f"key {key!r}", shape=shape, dtypes=dtypes)


def read_npy(
    path: str | os.PathLike,
    shape: Shape | None = None,
    dtypes: Sequence[np.dtype | type | str] | None = None,
) -> np.ndarray:
    """Read a ``.npy`` array (no pickle), validating shape and dtype like ``read_npz``."""
    path = _require_file(path, "a .npy array")
    array = _load_npy_like(path, lambda: np.load(path, allow_pickle=False), ".npy array")
    if not isinstance(array, np.ndarray):
        raise DataError(path, "not a .npy array")
    return check_array(path, array, name="array", shape=shape, dtypes=dtypes)


def checked_intrinsics(
    path: str | os.PathLike, matrix: np.ndarray, width: int, height: int
) -> Intrinsics:
    """``Intrinsics`` from a (3, 3) / (4, 4) matrix read from ``path``, valid at ``width`` x
    ``height``; rejects non-positive focal lengths and a principal point outside the image."""
    try:
        k = Intrinsics.from_matrix(matrix, width, height)
    except ValueError as err:
        raise DataError(path, f"invalid intrinsic ({err})") from err
    if not (0 <= k.cx < width and 0 <= k.cy < height):
        raise DataError(
            path, f"principal point ({k.cx}, {k.cy}) outside the {width}x{height} image"
        )
    return k


# ----------------------------------------------------------------------------------- writers
@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (same suffix); rename it over ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_exr_depth(path: str | os.PathLike, depth: np.ndarray) -> None:
    """Write (H, W) depth in metres as OpenEXR: one float32 channel ``Z``, ZIP compression."""
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    check_array(path, depth, name="depth", shape=(None, None))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp, OpenEXR.File(header, {"Z": depth}) as exr:
        exr.write(str(tmp))


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """Write arrays into a compressed ``.npz`` archive under their keyword names."""
    if not arrays:
        raise ValueError(f"{path}: write_npz needs at least one array")
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        np.savez_compressed(handle, **arrays)


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write one array as ``.npy``."""
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        np.save(handle, np.asarray(array), allow_pickle=False)


def write_rgb(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 image; the format follows the suffix (``.png``, ``.jpg``)."""
    check_array(path, np.asarray(rgb), name="image", shape=(None, None, 3), dtypes=[np.uint8])
    with atomic_path(path) as tmp:
        Image.fromarray(np.asarray(rgb)).save(tmp, quality=95)  # quality only affects JPEG


def write_png_depth(path: str | os.PathLike, depth: np.ndarray, scale: float = 4000.0) -> None:
    """Write (H, W) depth in metres as a 16-bit PNG of round(depth * ``scale``) (Matterport)."""
    depth = np.asarray(depth, dtype=np.float64)
    _check_depth(Path(path), check_array(path, depth, name="depth", shape=(None, None)))
    raw = np.rint(depth * scale)
    if raw.max(initial=0) > 65535:
        raise DataError(path, f"depth {depth.max()} m exceeds the 16-bit range at scale {scale}")
    with atomic_path(path) as tmp:
        Image.fromarray(raw.astype(np.uint16)).save(tmp)
