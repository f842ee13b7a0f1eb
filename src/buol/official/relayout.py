"""Re-layouts between a released tensor and buol's tensor of the same parameter.

Each entry of ``LAYOUTS`` is ``(to_buol, to_official)``: ``to_buol(t, shape)`` turns the released
tensor ``t`` into buol's tensor of ``shape``; ``to_official(t, shape)`` is its inverse.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

Relayout = Callable[[Tensor, torch.Size], Tensor]


def _same(t: Tensor, shape: torch.Size) -> Tensor:
    return t  # the loader checks the shape and names the key when it differs


def _me_kernel_to_buol(t: Tensor, shape: torch.Size) -> Tensor:
    """ME ``(K^3, in, out)`` (``(in, out)`` for 1^3 stride 1) -> ``nn.Conv3d`` (out, in, k, k, k).

    ME's kernel index is ``a0 + k * a1 + k^2 * a2`` (the first grid axis varies fastest,
    ``kernel_region.hpp``), so viewed as (k, k, k) its dims are (a2, a1, a0); buol's grid axes
    0, 1, 2 are the official coordinates 1, 2, 3 (x, y, z of the 3D-Front volume as stored).
    """
    if t.dim() == 2:
        return t.t().reshape(shape)
    k = shape[2]
    return t.reshape(k, k, k, shape[1], shape[0]).permute(4, 3, 2, 1, 0).contiguous()


def _me_kernel_to_official(t: Tensor, shape: torch.Size) -> Tensor:
    if len(shape) == 2:
        return t.flatten(1).t().contiguous()
    return t.permute(4, 3, 2, 1, 0).reshape(shape).contiguous()


def _me_transposed_to_buol(t: Tensor, shape: torch.Size) -> Tensor:
    """ME transposed ``(K^3, in, out)`` -> ``nn.ConvTranspose3d``-like (in, out, k, k, k)."""
    k = shape[2]
    return t.reshape(k, k, k, shape[0], shape[1]).permute(3, 4, 2, 1, 0).contiguous()


def _me_transposed_to_official(t: Tensor, shape: torch.Size) -> Tensor:
    return t.permute(4, 3, 2, 0, 1).reshape(shape).contiguous()


def _vector(t: Tensor, shape: torch.Size) -> Tensor:
    """ME's ``(1, C)`` norm weight / bias and convolution bias <-> torch's ``(C,)``."""
    return t.reshape(shape).contiguous()


LAYOUTS: dict[str, tuple[Relayout, Relayout]] = {
    "same": (_same, _same),
    "me_kernel": (_me_kernel_to_buol, _me_kernel_to_official),
    "me_transposed": (_me_transposed_to_buol, _me_transposed_to_official),
    "me_vector": (_vector, _vector),
}
