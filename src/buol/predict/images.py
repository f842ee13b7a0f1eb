"""Any photo to a model input: decoding, conversion, centre crop / resize, camera intrinsics.

The camera is given at the photo's own size; cropping shifts the principal point by the
crop offset, and resizing follows ``Intrinsics.rescale`` (the reference's ``adjust_intrinsic``
rule), so the frustum grid of a prediction is that of the photo's real camera.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from buol.data.io import read_npy
from buol.geometry import FRONT3D_INTRINSICS, Intrinsics

FITS = ("crop", "resize", "official")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# The camera of the Matterport3D sample frame (../shared/reference-data), at 320 x 240. Its
# cameras differ slightly per frame; pass the frame's own with 'intrinsics="fx,fy,cx,cy"' or .npy.
MATTERPORT_INTRINSICS = Intrinsics(
    fx=269.42, fy=252.6984375, cx=159.21068022, cy=125.21473998, width=320, height=240
)
PRESETS = {"front3d": FRONT3D_INTRINSICS, "matterport": MATTERPORT_INTRINSICS}
INTRINSICS_HELP = (
    "'intrinsics=\"fx,fy,cx,cy\"' (pixels, at the photo's own size; quoted, or Hydra reads the "
    "commas as a sweep), intrinsics=front3d (60 degree "
    "horizontal field of view), intrinsics=matterport, or intrinsics=PATH.npy (3x3 or 4x4 "
    "matrix at the photo's size)"
)


class InputError(ValueError):
    """A photo or its camera cannot be used; the message names the file or option at fault."""


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Decode an image file as (H, W, 3) uint8 RGB.

    Grey and palette images are expanded to RGB, alpha is composited on white, and 16-bit or
    32-bit images (PNG ``I;16``, ``I``, TIFF ``F``) are scaled from their own range to 0..255.

    Raises:
        InputError: missing, unreadable or undecodable file (the message names it).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image file not found")
    try:
        with Image.open(path) as image:
            image.load()
            return _to_rgb(image)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise InputError(f"{path}: cannot read the image ({err})") from err


def _to_rgb(image: Image.Image) -> np.ndarray:
    if image.mode in ("I;16", "I;16B", "I;16L", "I", "F"):  # high bit depth: own range to 8 bit
        values = np.asarray(image, dtype=np.float64)
        top = 65535.0 if image.mode.startswith("I;16") else max(float(values.max()), 1.0)
        grey = np.clip(np.rint(values * 255.0 / top), 0, 255).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=2)
    if image.mode in ("RGBA", "LA", "PA") or "transparency" in image.info:
        rgba = image.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return np.asarray(Image.alpha_composite(white, rgba).convert("RGB"))
    return np.asarray(image.convert("RGB"))


def parse_intrinsics(spec: str | None, width: int, height: int) -> Intrinsics:
    """The camera of a ``width`` x ``height`` photo from the ``intrinsics=`` option.

    Raises:
        InputError: no option given, or one that cannot be parsed (the message lists the forms).
    """
    if spec is None or str(spec).strip() == "":
        raise InputError(f"no camera intrinsics given; pass {INTRINSICS_HELP}")
    text = str(spec).strip()
    if text.lower() in PRESETS:
        return PRESETS[text.lower()].rescale(width, height)
    if text.endswith(".npy"):
        matrix = read_npy(text, dtypes=("float32", "float64"))
        try:
            return Intrinsics.from_matrix(matrix, width, height)
        except ValueError as err:
            raise InputError(f"intrinsics={text}: {err}") from err
    parts = text.replace(" ", "").split(",")
    try:
        fx, fy, cx, cy = (float(p) for p in parts)
        return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height)
    except ValueError as err:
        raise InputError(
            f"intrinsics={text!r} is not understood ({err}); pass {INTRINSICS_HELP}"
        ) from err


@dataclass(frozen=True)
class ModelInput:
    """One photo prepared for the model.

    Attributes:
        image: (H, W, 3) uint8 at the model's input size.
        camera: intrinsics valid at that size.
        crop: (left, top, width, height) of the photo region that was kept, photo pixels.
    """

    image: np.ndarray
    camera: Intrinsics
    crop: tuple[int, int, int, int]


def fit_to_model(
    rgb: np.ndarray, camera: Intrinsics, size: tuple[int, int], *, fit: str = "crop"
) -> ModelInput:
    """Bring an (h, w, 3) uint8 photo and its camera to the model's input ``size`` = (W, H).

    ``fit="crop"`` first cuts the largest centred region of the model's aspect ratio (pixels
    keep their shape, as in training), ``fit="resize"`` stretches the whole photo, bilinear
    (antialiased when shrinking). ``fit="official"`` stretches it as the official ``demo.py``
    does, with PIL's default ``Image.resize`` filter (bicubic). The camera follows
    ``Intrinsics.rescale``.
    """
    if fit not in FITS:
        raise InputError(f"fit must be one of {', '.join(FITS)}, got {fit!r}")
    height, width = rgb.shape[:2]
    if (camera.width, camera.height) != (width, height):
        raise InputError(
            f"camera is given at {camera.width}x{camera.height}, photo is {width}x{height}"
        )
    left, top, cw, ch = 0, 0, width, height
    if fit == "crop":
        target = size[0] / size[1]
        cw, ch = (
            (round(height * target), height)
            if width / height > target
            else (width, round(width / target))
        )
        left, top = (width - cw) // 2, (height - ch) // 2
    if min(cw, ch) < 2:
        raise InputError(f"photo of {width}x{height} pixels is too small")
    region = rgb[top : top + ch, left : left + cw]
    cropped = Intrinsics(fx=camera.fx, fy=camera.fy, cx=camera.cx - left, cy=camera.cy - top,
                         width=cw, height=ch)  # fmt: skip
    image = region
    if (cw, ch) != tuple(size):
        pil = Image.fromarray(np.ascontiguousarray(region))
        # demo.py calls image.resize([320, 240]): PIL's default filter, whatever it is
        image = np.asarray(pil.resize(size) if fit == "official" else
                           pil.resize(size, Image.Resampling.BILINEAR))  # fmt: skip
    image = np.array(image)  # own, writeable copy (PIL arrays are read-only)
    return ModelInput(image=image, camera=cropped.rescale(*size), crop=(left, top, cw, ch))


def list_images(path: str | os.PathLike) -> list[Path]:
    """One image file, or the image files of a folder (sorted, by suffix); error if none."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise InputError(f"input={path}: no such file or folder")
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(
            f"input={path}: no image files ({', '.join(IMAGE_SUFFIXES)}) in the folder"
        )
    return files
