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


LAYOUTS: dict[str, tuple[Relayout, Relayout]] = {"same": (_same, _same)}
