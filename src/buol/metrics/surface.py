"""Input validation and the surface voxels of each segment of one frame."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from buol.classes import VOID, is_in
from buol.metrics.protocol import PRQProtocol
from buol.metrics.segments import build_segments

_MAX_INSTANCE = (1 << 31) - 1
_RUN = 64  # voxels per run of the labelled-voxel scan
_ARTICLE = {"integer": "an", "float": "a", "bool": "a"}


@dataclass(frozen=True)
class SurfaceSegments:
    """Segments of one side of one frame and their surface voxels.

    Attributes:
        coords: (3, N) int64 coordinates (rows x, y, z) of the surface voxels in a segment.
        member: (N,) int64 segment of each of those voxels.
        classes: (S,) int64 category of each segment, in reference order.
        grid_shape: (X, Y, Z) of the volume.
    """

    coords: torch.Tensor
    member: torch.Tensor
    classes: torch.Tensor
    grid_shape: tuple[int, int, int]


def check_inputs(**tensors: torch.Tensor | None) -> list[dict[str, torch.Tensor | None]]:
    """Validate the metric's inputs and split them into frames.

    Args:
        tensors: ``pred_semantic``, ``pred_instance``, ``gt_semantic``, ``gt_instance``
            (integer, (B, X, Y, Z) or (X, Y, Z)), ``pred_distance``, ``gt_distance`` (float,
            same shape, or None) and ``frustum_mask`` (bool, (X, Y, Z) or the volumes' shape,
            or None).

    Returns:
        One dict per frame with the same keys and (X, Y, Z) tensors (or None).

    Raises:
        ValueError: naming the argument with the wrong type, dtype, shape or device.
    """
    ref_name = "gt_semantic"
    ref = tensors[ref_name]
    _require_tensor(ref_name, ref)
    if ref.ndim not in (3, 4):
        raise ValueError(f"{ref_name} must be (B, X, Y, Z) or (X, Y, Z), got {tuple(ref.shape)}")
    for name, value in tensors.items():
        if value is None and name in ("pred_distance", "gt_distance", "frustum_mask"):
            continue
        _require_tensor(name, value)
        if value.device != ref.device:
            raise ValueError(f"{name} is on {value.device} but {ref_name} on {ref.device}")
        kind = _dtype_kind(value.dtype)
        want = {"frustum_mask": "bool"}.get(name, "float" if "distance" in name else "integer")
        if kind != want:
            raise ValueError(f"{name} must be {_ARTICLE[want]} {want} tensor, got {value.dtype}")
        shapes = [ref.shape] + ([ref.shape[-3:]] if name == "frustum_mask" else [])
        if value.shape not in shapes:
            raise ValueError(
                f"{name} has shape {tuple(value.shape)} but {ref_name} has {tuple(ref.shape)}"
            )
    batched = {
        name: (None if v is None else v if v.ndim == ref.ndim == 4 else v.unsqueeze(0))
        for name, v in tensors.items()
    }
    if ref.ndim == 4 and batched["frustum_mask"] is not None:
        batched["frustum_mask"] = batched["frustum_mask"].expand(ref.shape)
    size = 1 if ref.ndim == 3 else ref.shape[0]
    return [{k: (None if v is None else v[b]) for k, v in batched.items()} for b in range(size)]


def surface_segments(
    semantic: torch.Tensor,
    instance: torch.Tensor,
    distance: torch.Tensor | None,
    *,
    protocol: PRQProtocol,
    names: tuple[str, str],
) -> SurfaceSegments:
    """Segments of one (X, Y, Z) frame and the surface voxels (|df| < threshold) of each.

    Segments are built from every labelled voxel, as the references build them from the whole
    volume, so a segment without surface voxels still exists (with an empty mask).

    Args:
        semantic, instance: (X, Y, Z) integer volumes.
        distance: (X, Y, Z) float distance field in voxels, or None (every voxel is surface).
        protocol: the rules.
        names: argument names of ``semantic`` and ``instance`` for error messages.

    Raises:
        ValueError: labels outside the class table or negative / too large instance ids.
    """
    labelled, (sem, ins, dist) = _labelled_voxels(semantic, instance, distance)
    sem, ins = sem.long(), ins.long()
    _check_labels(sem, ins, protocol, names)
    segments = build_segments(sem, ins, rule=protocol.segments, class_table=protocol.class_table)
    keep = segments.index >= 0
    if dist is not None:
        keep &= dist.abs() < protocol.surface_threshold
    coords = _unravel(labelled[keep], semantic.shape)
    return SurfaceSegments(
        coords=coords,
        member=segments.index[keep],
        classes=segments.classes,
        grid_shape=tuple(semantic.shape),
    )


def _unravel(flat: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """(N,) int64 flat indices into an (X, Y, Z) volume -> (3, N) coordinates."""
    _, y, z = shape
    rest, k = _divmod(flat, z)
    i, j = _divmod(rest, y)
    return torch.stack((i, j, k))


def _divmod(x: torch.Tensor, d: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(x // d, x % d) of a non-negative int64 tensor. A shift and a mask when d is a power of
    two (every grid of the references), several times cheaper per element than int64 division.
    """
    if d & (d - 1) == 0:
        return x >> (d.bit_length() - 1), x & (d - 1)
    return x // d, x % d


def _check_labels(
    sem: torch.Tensor, ins: torch.Tensor, protocol: PRQProtocol, names: tuple[str, str]
) -> None:
    bad = ~is_in(sem, (VOID, *protocol.class_table.categories))
    if bad.any():
        found = sem[bad].unique()[:8].tolist()
        raise ValueError(
            f"{names[0]} contains labels {found} outside the class table "
            f"{protocol.class_table.categories} (0 = free space)"
        )
    if ins.numel() and (ins.min() < 0 or ins.max() > _MAX_INSTANCE):
        raise ValueError(
            f"{names[1]} holds ids in [{ins.min().item()}, {ins.max().item()}] on labelled "
            f"voxels; expected 0 <= id <= {_MAX_INSTANCE}"
        )


def _labelled_voxels(
    semantic: torch.Tensor, *others: torch.Tensor | None
) -> tuple[torch.Tensor, list[torch.Tensor | None]]:
    """Voxels of an (X, Y, Z) volume with a label != 0, and the values of every volume there.

    Returns:
        ((N,) int64 ascending flat indices, [(N,) values of ``semantic`` and of each of
        ``others`` (None stays None)]).
    """
    run = _RUN if semantic.numel() % _RUN == 0 else semantic.shape[-1]
    rows = semantic.contiguous().view(-1, run)
    # A max over the raw bytes finds the runs holding a label (negative ones too) at memory
    # speed; nonzero(), several times slower per voxel, then searches only those runs.
    hit = rows.view(torch.uint8).amax(dim=1).nonzero().squeeze(1)
    gathered = rows.index_select(0, hit).view(-1)
    found = gathered.nonzero().squeeze(1)
    row, col = _divmod(found, run)
    flat = hit.index_select(0, row).mul_(run).add_(col)
    # The labels come from the compact copy of the hit runs, not from the whole volume again.
    values = [gathered.index_select(0, found)] + [
        None if vol is None else vol.reshape(-1).index_select(0, flat) for vol in others
    ]
    return flat, values


def _require_tensor(name: str, value: object) -> None:
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")


def _dtype_kind(dtype: torch.dtype) -> str:
    if dtype == torch.bool:
        return "bool"
    if dtype.is_floating_point:
        return "float"
    return "complex" if dtype.is_complex else "integer"
