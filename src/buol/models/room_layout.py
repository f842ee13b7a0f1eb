"""The room-layout far bound of BUOL's occupancy-aware lifting (official code, reference §7.2).

Behind the visible surface, BUOL lifts up to 5 planes beyond an estimate of the room's walls and
floor: the depth of the (eroded) layout pixels, summarised per image row and column.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from buol.classes import CEILING, FLOOR, WALL


def _first_nonzero(values: torch.Tensor, *, from_end: bool) -> torch.Tensor:
    """(B, n) -> (B,) the first non-zero entry from the start (or end), 0 when there is none."""
    if from_end:
        values = values.flip(1)
    index = (values != 0).to(torch.uint8).argmax(1, keepdim=True)
    return values.gather(1, index).squeeze(1)


def _fill_gaps(values: torch.Tensor) -> torch.Tensor:
    """Zeros of (B, n) non-negative vectors filled as the official ``find_none`` does.

    The official loop visits zeros left to right, writing max(min of the non-zeros on the left,
    min of the non-zeros on the right) back in place, so earlier fills count as left values. In
    closed form: when the vector starts with a zero, every left minimum becomes the global
    minimum (the leading zeros are filled with it); otherwise it is the prefix minimum.
    """
    inf = torch.full_like(values, float("inf"))
    nonzero = values != 0
    masked = torch.where(nonzero, values, inf)
    prefix = torch.cat((inf[:, :1], masked.cummin(1).values[:, :-1]), 1)
    suffix = masked.flip(1).cummin(1).values.flip(1)
    suffix = torch.cat((suffix[:, 1:], inf[:, :1]), 1)
    global_min = masked.amin(1, keepdim=True).expand_as(values)
    left = torch.where(~nonzero[:, :1], global_min, prefix)
    left, right = (torch.where(t.isinf(), torch.zeros_like(t), t) for t in (left, suffix))
    return torch.where(nonzero, values, torch.maximum(left, right))


def room_layout_depth(
    depth: torch.Tensor,
    semantic: torch.Tensor,
    *,
    layout_classes: tuple[int, ...] = (WALL, FLOOR, CEILING),
    erosion: int = 5,
) -> torch.Tensor:
    """Per-pixel far bound from the room layout (official code, reference §7.2).

    Layout pixels (eroded by an ``erosion`` x ``erosion`` min-pool) keep their depth; zeros in the
    border rows/columns take the first non-zero row/column maximum from that side; then
    d_room(v, u) = min(col_max[u], row_max[v]) after filling zero gaps of both vectors.

    Args:
        depth: (B, h, w) float32 predicted depth, metres.
        semantic: (B, h, w) int64 predicted category per pixel.
        layout_classes: categories that bound the room (wall, floor, ceiling).
        erosion: odd min-pool size.

    Returns:
        (B, h, w) float32 depth bound, metres; 0 where the frame has no layout pixel at all.
    """
    layout = torch.isin(semantic, torch.tensor(layout_classes, device=semantic.device))
    eroded = -F.max_pool2d(-layout[:, None].float(), erosion, 1, erosion // 2)[:, 0]
    room = depth * (eroded > 0.5)
    row_max, col_max = room.amax(2), room.amax(1)  # (B, h), (B, w)
    padded = room.clone()
    for rows, index, from_end in ((True, 0, False), (True, -1, True), (False, 0, False),
                                  (False, -1, True)):
        line = room[:, index, :] if rows else room[:, :, index]
        fill = _first_nonzero(row_max if rows else col_max, from_end=from_end)[:, None]
        line = torch.where(line == 0, fill, line)
        if rows:
            padded[:, index, :] = line
        else:
            padded[:, :, index] = line
    col, row = _fill_gaps(padded.amax(1)), _fill_gaps(padded.amax(2))
    return torch.minimum(col[:, None, :], row[:, :, None])
