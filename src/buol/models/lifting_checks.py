"""Input checks of the lifting: each names the input and the shape it got and expected."""

from __future__ import annotations

import torch


def check_depth(depth: torch.Tensor) -> torch.Tensor:
    """(B, 1, h, w) or (B, h, w) float, finite -> (B, h, w)."""
    if depth.dim() == 4 and depth.shape[1] == 1:
        depth = depth[:, 0]
    if depth.dim() != 3 or not depth.is_floating_point():
        raise ValueError(f"depth must be a float (B, 1, h, w) or (B, h, w) tensor, got "
                         f"{tuple(depth.shape)} {depth.dtype}")
    if not torch.isfinite(depth).all():
        raise ValueError("depth contains NaN or inf")
    return depth


def check_intrinsic(intrinsic: torch.Tensor, batch: int) -> torch.Tensor:
    """(3, 3) or (B, 3, 3) -> (B, 3, 3) float64 on the CPU (projections are computed there)."""
    if intrinsic.shape == (3, 3):
        intrinsic = intrinsic.expand(batch, 3, 3)
    if intrinsic.shape != (batch, 3, 3):
        raise ValueError(f"intrinsic must be (3, 3) or ({batch}, 3, 3), got "
                         f"{tuple(intrinsic.shape)}")
    return intrinsic.detach().cpu().double()


def check_map(name: str, value: torch.Tensor | None, b: int, h: int, w: int,
              channels: int | None = None) -> None:
    """``value`` must be a (b, channels, h, w) map (any C when ``channels`` is None)."""
    if value is None:
        raise ValueError(f"{name} is required by this lifting mode")
    if value.dim() != 4 or value.shape[0] != b or value.shape[2:] != (h, w) or (
            channels is not None and value.shape[1] != channels):
        expected = f"({b}, {channels if channels is not None else 'C'}, {h}, {w})"
        raise ValueError(f"{name} has shape {tuple(value.shape)}, expected {expected}")
