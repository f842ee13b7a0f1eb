"""Pairwise overlaps of thickened segment masks, for all segments of a frame at once.

Thickening is a box max-filter of each segment's mask, so masks of neighbouring segments
overlap afterwards and one label volume cannot hold them. Each segment instead owns one bit of
an integer volume: the filter becomes a bitwise OR over the box, which is separable, and one
pass serves every segment. Only same-category pairs are ever compared, so segments are grouped
by category and numbered within their group.

The volume is block-sparse: the output grid is cut into ``tile``^3 blocks and only blocks that
some surface voxel reaches are materialised, one (group, block) at a time, each with the input
margin its window needs. Work therefore scales with the surface area, not with the bounding box
of a room. Device-agnostic torch, no Python loop over voxels.
"""

from __future__ import annotations

import itertools
import math

import torch

# (bits per word, dtype): the narrowest integer that holds one bit per segment of a group.
_WORDS = ((8, torch.uint8), (15, torch.int16), (31, torch.int32), (63, torch.int64))
_FLOAT32_EXACT = 1 << 24  # float32 sums of 0/1 stay exact below this count


def thickened_overlaps(
    coords: torch.Tensor,
    group: torch.Tensor,
    member: torch.Tensor,
    num_masks: list[int],
    *,
    grid_shape: tuple[int, int, int],
    window: tuple[int, int, int],
    frustum: torch.Tensor | None = None,
    tile: int = 8,
) -> dict[int, torch.Tensor]:
    """Voxel counts of the pairwise intersections of thickened masks, per group.

    Mask k of group g is the set of voxels n with ``group[n] == g`` and ``member[n] == k``. Its
    thickened version is set at output voxel v when some voxel u of the mask lies in
    ``[stride * v + lo, stride * v + hi]`` on every axis (``PRQProtocol.window``), v is inside
    the output grid of ``(G - 1) // stride + 1`` voxels per axis, and ``frustum`` is set at
    ``stride * v``.

    Args:
        coords: (3, N) int64 voxel coordinates (rows x, y, z) in the full-resolution grid.
        group: (N,) int64 group (category) of each voxel, in [0, len(num_masks)).
        member: (N,) int64 mask of each voxel within its group, in [0, num_masks[group]); a
            (voxel, group, mask) triple may occur only once, and a voxel may carry several masks.
        num_masks: K_g, number of masks of each group (masks without voxels are allowed).
        grid_shape: (X, Y, Z) of the full-resolution grid.
        window: (stride, lo, hi), stride 1 or 2, hi >= lo.
        frustum: (X, Y, Z) bool full-resolution frustum mask, or None for everything.
        tile: block edge in output voxels.

    Returns:
        For each group with K_g > 0: (K_g, K_g) int64, entry (i, j) = |T_i ∩ T_j|, so the
        diagonal holds the areas |T_i|.
    """
    device = coords.device
    result = {
        g: torch.zeros(k, k, dtype=torch.long, device=device) for g, k in enumerate(num_masks) if k
    }
    if coords.shape[1] == 0:
        return result
    stride, lo, hi = window
    span = stride * (tile - 1) + hi - lo + 1  # input extent of a block
    g_out = [(g - 1) // stride + 1 for g in grid_shape]
    blocks = [-(-g // tile) for g in g_out]
    per_group = math.prod(blocks)
    bits_per_word, dtype = next((w for w in _WORDS if max(num_masks) <= w[0]), _WORDS[-1])
    words = -(-max(num_masks) // bits_per_word)

    placements = _placements(coords, group * per_group, window, tile, span, blocks)
    present = torch.zeros(len(num_masks) * per_group, dtype=torch.bool, device=device)
    for key, _, _ in placements:
        present[key] = True
    block_keys = present.nonzero().squeeze(1)  # sorted by (group, block)
    compact = present.cumsum(0) - 1
    word = member // bits_per_word
    bit = (torch.ones_like(member) << (member % bits_per_word)).to(dtype)
    vol = torch.zeros(block_keys.numel() * words * span**3, dtype=dtype, device=device)
    for key, position, vox in placements:
        slot = compact.index_select(0, key) * words
        if words > 1:
            slot += word if vox is None else word.index_select(0, vox)
        # accumulate: distinct masks of a voxel own distinct bits, so their sum is their OR.
        value = bit if vox is None else bit.index_select(0, vox)
        vol.index_put_((slot * span**3 + position,), value, accumulate=True)
    vol = vol.view(-1, words, span, span, span)
    for dim in (2, 3, 4):
        vol = _or_filter(vol, dim, tile, stride, hi - lo + 1)
    vol.masked_fill_(~_inside(block_keys % per_group, blocks, tile, g_out, stride, frustum), 0)

    counts = torch.bincount(block_keys // per_group, minlength=len(num_masks)).tolist()
    start = 0
    for g, count in enumerate(counts):
        if count:
            result[g] = _gram(vol[start : start + count], num_masks[g], bits_per_word)
        start += count
    return result


def _placements(
    coords: torch.Tensor,
    key_base: torch.Tensor,
    window: tuple[int, int, int],
    tile: int,
    span: int,
    blocks: list[int],
) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]]:
    """Every (block, voxel) pair where the voxel lies in the block's input extent.

    Block b along an axis reads inputs [step * b + lo, step * b + lo + span) with
    step = stride * tile, so a voxel lies in one block per axis or, near a border, in the next
    ones too. Pairs come in chunks, one per offset to the voxel's first block.

    Returns:
        Chunks of ((P,) int64 block key = ``key_base`` of the voxel + linear block index,
        (P,) int64 position of the voxel in the block's (span, span, span) input, (P,) int64
        voxel index, or None for the first chunk, which holds every voxel in order).
    """
    stride, lo, _ = window
    step = stride * tile
    limit = torch.tensor(blocks, device=coords.device)[:, None] - 1
    # In-place arithmetic: each fresh (3, N) temporary costs more in page faults than in math.
    first = _floor_div_(coords.neg().add_(lo + span - 1), step).neg_().clamp_(min=0)
    more = _floor_div_(coords - lo, step)  # last block per axis, then blocks beyond the first
    torch.minimum(more, limit, out=more).sub_(first)
    local = (coords - lo).add_(first, alpha=-step)
    key0 = (first[0] * blocks[1]).add_(first[1]).mul_(blocks[2]).add_(first[2]).add_(key_base)
    position0 = (local[0] * span).add_(local[1]).mul_(span).add_(local[2])
    chunks: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]] = [(key0, position0, None)]
    reach = (span - 1) // step + 1  # most blocks per axis that one voxel lies in
    reaches = {(a, k): more[a] >= k for a in range(3) for k in range(1, reach)}
    for offset in itertools.product(range(reach), repeat=3):
        if not any(offset):
            continue
        ok = None
        for axis, k in enumerate(offset):
            if k:
                ok = reaches[axis, k] if ok is None else ok & reaches[axis, k]
        vox = ok.nonzero().squeeze(1)
        dkey = _dot(offset, (blocks[1] * blocks[2], blocks[2], 1))
        dpos = step * _dot(offset, (span * span, span, 1))
        chunks.append(
            (key0.index_select(0, vox) + dkey, position0.index_select(0, vox) - dpos, vox)
        )
    return chunks


def _floor_div_(x: torch.Tensor, divisor: int) -> torch.Tensor:
    """In-place floor division of an int64 tensor; an arithmetic shift for powers of two (the
    default tile 8 at stride 1 or 2), which is several times cheaper than an int64 division."""
    if divisor & (divisor - 1) == 0:
        return x.bitwise_right_shift_(divisor.bit_length() - 1)
    return x.floor_divide_(divisor)


def _dot(a: tuple[int, ...], b: tuple[int, ...]) -> int:
    return sum(x * y for x, y in zip(a, b))


def _inside(
    block_index: torch.Tensor,
    blocks: list[int],
    tile: int,
    g_out: list[int],
    stride: int,
    frustum: torch.Tensor | None,
) -> torch.Tensor:
    """(T, 1, tile, tile, tile) bool: output voxel inside the grid and the frustum."""
    bx = block_index // (blocks[1] * blocks[2])
    by = block_index // blocks[2] % blocks[1]
    bz = block_index % blocks[2]
    ramp = torch.arange(tile, device=block_index.device)
    axes = [b[:, None] * tile + ramp for b in (bx, by, bz)]  # (T, tile) output coordinates
    valid = [v < g for v, g in zip(axes, g_out)]
    inside = valid[0][:, :, None, None] & valid[1][:, None, :, None] & valid[2][:, None, None, :]
    if frustum is not None:
        _, y, z = frustum.shape
        ix, iy, iz = (stride * v.clamp(max=g - 1) for v, g in zip(axes, g_out))
        flat = (ix * (y * z))[:, :, None, None] + (iy * z)[:, None, :, None] + iz[:, None, None, :]
        inside &= frustum.reshape(-1).index_select(0, flat.view(-1)).view(flat.shape)
    return inside.unsqueeze(1)


def _or_filter(vol: torch.Tensor, dim: int, count: int, stride: int, width: int) -> torch.Tensor:
    """out[j] = OR of vol[stride * j + d] for d in [0, width), along ``dim``."""
    stop = stride * (count - 1) + 1
    lead = (slice(None),) * dim
    out = vol[lead + (slice(0, stop, stride),)].clone()
    for d in range(1, width):
        out |= vol[lead + (slice(d, stop + d, stride),)]
    return out


def _gram(blocks: torch.Tensor, num_masks: int, bits_per_word: int) -> torch.Tensor:
    """(K, K) int64 co-occurrence counts of the mask bits over all voxels of the blocks."""
    words = blocks.shape[1]
    flat = blocks.transpose(0, 1).reshape(words, -1)
    values = flat[:, flat.ne(0).any(dim=0)]  # (words, Nc) covered voxels only
    k = torch.arange(num_masks, device=blocks.device)
    shift = (k % bits_per_word).to(values.dtype).unsqueeze(1)
    onehot = (values[k // bits_per_word] >> shift) & 1  # (K, Nc)
    onehot = onehot.to(torch.float32 if values.shape[1] < _FLOAT32_EXACT else torch.float64)
    # Exact counts need the float32 product: an enclosing bf16 autocast would round every count
    # above 256 (found by predict.py's round trip: PRQ 69.82 instead of 70.05).
    with torch.autocast(onehot.device.type, enabled=False):
        return (onehot @ onehot.T).round().long()
