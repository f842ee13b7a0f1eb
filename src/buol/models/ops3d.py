"""Functional ops on (B, C, D, H, W) volumes: trilinear upsampling (dense and at given voxels),
binary dilation and the k4 stride-2 transposed convolution of the decoders.

Upsampling of the stride-2 heads to the full grid is trilinear with ``align_corners=True``, as
the official densification (``bottom_up.py``): output voxel ``x`` reads input
``x (in - 1) / (out - 1)`` (128^3 -> 256^3: ``k`` -> ``0.498 k``), so the corner voxels of both
grids coincide.
"""

from __future__ import annotations

from itertools import product
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor


def upsample(
    x: Tensor,
    size: tuple[int, ...] | torch.Size,
    mode: Literal["trilinear", "nearest"] = "trilinear",
) -> Tensor:
    """Resize (B, C, d, h, w) to ``size``: trilinear, ``align_corners=True`` (module docstring),
    or nearest."""
    if mode == "nearest":
        return F.interpolate(x, size=tuple(size), mode="nearest")
    return F.interpolate(x, size=tuple(size), mode="trilinear", align_corners=True)


def upsample_at(
    x: Tensor, index: tuple[Tensor, Tensor, Tensor, Tensor], size: tuple[int, int, int]
) -> Tensor:
    """``upsample(x, size)[b, :, i, j, k]`` at given voxels without building the dense volume.

    Same source coordinates and weights as the trilinear ``align_corners=True`` kernel
    (src = dst * (in - 1) / (out - 1), 0 when out = 1), so losses on a few voxels of the full
    grid cost a gather instead of a full-grid upsampling.

    Args:
        x: (B, C, d, h, w) float volume.
        index: (b, i, j, k), four (N,) int64 tensors of voxels of the (B, *size) grid.
        size: the full grid (D, H, W).

    Returns:
        (N, C) float, the upsampled values at the voxels.
    """
    corners = []
    for dst, n_in, n_out in zip(index[1:], x.shape[2:], size, strict=True):
        scale = (n_in - 1) / (n_out - 1) if n_out > 1 else 0.0
        src = (dst.to(x.dtype) * scale).clamp(0, n_in - 1)
        low = src.long()  # src >= 0, so truncation is floor
        weight = (src - low)[:, None]
        corners.append(((low, 1 - weight), ((low + 1).clamp(max=n_in - 1), weight)))
    # One (B * d * h * w, C) copy and flat row indices: index_select (backward: index_add_)
    # instead of four-tensor advanced indexing (backward: a sorting index_put_); the same
    # values, 1.25x faster forward + backward at the four sizes of a BUOL batch's losses
    # (one CPU thread, 51-78k voxels, 1-13 channels).
    d, h, w = x.shape[2:]
    rows = x.movedim(1, -1).reshape(-1, x.shape[1])
    base = index[0] * (d * h * w)
    out = x.new_zeros(len(index[0]), x.shape[1])
    for (i, wi), (j, wj), (k, wk) in product(*corners):
        out = out + rows.index_select(0, base + (i * h + j) * w + k) * (wi * wj * wk)
    return out


def dilate(mask: Tensor, kernel_size: int) -> Tensor:
    """Cubic binary dilation of a bool volume.

    Args:
        mask: (B, D, H, W) bool.
        kernel_size: odd edge length of the cube (the official code uses 5).

    Returns:
        (B, D, H, W) bool, True where any voxel of the centred cube is True.
    """
    if kernel_size < 1 or kernel_size % 2 != 1:
        raise ValueError(f"dilation kernel_size must be a positive odd int, got {kernel_size}")
    if mask.dim() != 4 or mask.dtype != torch.bool:
        raise ValueError(f"mask must be (B, D, H, W) bool, got {tuple(mask.shape)} {mask.dtype}")
    if kernel_size == 1:
        return mask
    # A cube is separable: OR of shifted copies along each axis in turn costs 3k boolean ops
    # per voxel (max_pool3d on a float copy is ~30x slower on CPU).
    r = kernel_size // 2
    for dim in (1, 2, 3):
        n = mask.shape[dim]
        pad = [0] * 6
        pad[2 * (3 - dim)] = pad[2 * (3 - dim) + 1] = r
        padded = F.pad(mask, pad)
        out = padded.narrow(dim, 0, n).clone()
        for shift in range(1, kernel_size):
            out |= padded.narrow(dim, shift, n)
        mask = out
    return mask


def bf16_short_depth(input: Tensor, weight: Tensor, extent: int) -> bool:
    """Whether a convolution of depth ``extent`` (voxels its kernel spans) must avoid the CPU
    bfloat16 weight-gradient kernel for this input."""
    if input.device.type != "cpu" or not (torch.is_grad_enabled() and weight.requires_grad):
        return False
    bf16 = (
        weight.dtype == torch.bfloat16
        or input.dtype == torch.bfloat16
        or (torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16)
    )
    return bf16 and input.dim() == 5 and input.shape[2] < extent


def conv_transpose(x: Tensor, weight: Tensor, size: tuple[int, ...] | torch.Size) -> Tensor:
    """``F.conv_transpose3d(x, weight, stride=2)`` cropped to ``size`` (the fine grid).

    In float32 on the CPU under bfloat16 when the input is shallower than the kernel, for the
    oneDNN bfloat16 weight-gradient bug of ``Conv3d`` (its docstring)."""
    if bf16_short_depth(x, weight, weight.shape[2]):
        with torch.autocast("cpu", enabled=False):
            out = F.conv_transpose3d(x.float(), weight.float(), stride=2)
        out = out if weight.dtype == torch.float32 else out.to(weight.dtype)
    else:
        out = F.conv_transpose3d(x, weight, stride=2)
    d, h, w = size
    return out[:, :, :d, :h, :w]
