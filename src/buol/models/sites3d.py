"""The site sets of the sparse 3D network at every stride, by the official code's rules.

``occ_lifting.py`` and ``bottom_up.py`` of the official code (``shared/reference/sparse-3d.md``):

- **Input** (stride 1): the lifted voxels. An empty frame gets one dummy site at the grid centre
  (the official (127, 127, 127) of 256^3), so every frame has statistics to normalise.
- **Padding**: zero-feature sites on ``frustum & dilate(lifted, padding_kernel)``. No convolution
  runs at stride 1 (the stem is stride 2) and a zero site adds nothing to a sum, so the padding
  only widens the stride-2 set; the official "floor to even coordinates" is that same widening.
- **Encoder** (strides 2 .. 16): a strided convolution outputs on the input sites floored to the
  new stride, so each level is the cells of the level below.
- **Decoder** (strides 8, 4, 2): the learned k4 stride-2 transposed convolution
  (``MinkowskiConvolutionTranspose``, ``expand_coordinates=True``) creates the fine cells
  2I .. 2I+3 per axis of every coarse site I (MinkowskiEngine numbers an even kernel's offsets
  0..3, not centred: the footprint of the parent's two children shifted by one fine cell
  forward, not a ring around them). The new sites are pruned to the grid and to
  ``mask_stride[s] = frustum & dilate(mask, prune_kernels[s])`` with ``mask = region & frustum``
  (``bottom_up.py``: ``max_pool3d(mask, 2^i + 1, 1, 2^(i-1))``, kernels 3, 5, 9 at the official
  3 cm), full-resolution masks read at the strided corner coordinates, then joined with the
  encoder level of the same stride (``sparse_cat_union``).
- **Output**: the stride-2 heads are kept where ``mask`` holds at their corner voxel
  (``Sites.output``) and the official densification fills the rest (``Model3D``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from buol.models.ops3d import dilate
from buol.models.sparse3d import Level

ENCODER_STRIDES = (2, 4, 8, 16)
DECODER_STRIDES = (8, 4, 2)


@dataclass(eq=False)
class Sites:
    """The levels of one batch: ``input`` (stride 1), ``encoder[s]`` and ``decoder[s]``;
    ``output`` (B, G, G, G) bool, the official ``mask = mask3d & frustum`` (full grid)."""

    input: Level
    encoder: dict[int, Level]
    decoder: dict[int, Level]
    output: Tensor

    def counts(self) -> dict[str, int]:
        """Sites per level summed over the batch, e.g. ``{"input": 5991, "enc2": ..., ...}``."""
        out = {"input": self.input.size}
        out |= {f"enc{s}": lvl.size for s, lvl in self.encoder.items()}
        return out | {f"dec{s}": lvl.size for s, lvl in self.decoder.items()}


def cells(mask: Tensor) -> Tensor:
    """(B, d, h, w) bool -> (B, ceil(d/2), ceil(h/2), ceil(w/2)) bool: cells holding a site."""
    return F.max_pool3d(mask[:, None].float(), 2, 2, ceil_mode=True)[:, 0] > 0


def children(mask: Tensor, size: tuple[int, int, int]) -> Tensor:
    """Cells of the finer lattice (``size``) a k4 stride-2 transposed convolution creates from
    the active coarse cells: 2I .. 2I+3 per axis of each coarse cell I, cropped to ``size``."""
    ones = mask.new_ones(1, 1, 4, 4, 4, dtype=torch.float32)
    reach = F.conv_transpose3d(mask[:, None].float(), ones, stride=2)[:, 0] > 0
    d, h, w = size
    return reach[:, :d, :h, :w]


def build_sites(
    lifted: Tensor,
    *,
    frustum: Tensor | None,
    region: Tensor,
    padding_kernel: int,
    prune_kernels: tuple[int, int, int],
) -> Sites:
    """Build every level from the lifted voxels.

    Args:
        lifted: (B, G, G, G) bool, the lifted voxels (``lifted["mask"]``).
        frustum: (B, G, G, G) bool valid frustum voxels, or None (no bound).
        region: (B, G, G, G) bool output region (the model's ``region_kernel`` dilation of
            ``lifted``; the official ``mask3d``).
        padding_kernel: odd edge of the padding dilation (1: no padding).
        prune_kernels: odd edges of the dilations of ``region & frustum`` that bound the
            decoder levels at strides 2, 4 and 8.
    """
    empty = ~lifted.flatten(1).any(1)
    sites = lifted.clone()
    if empty.any():
        centre = lifted.shape[1] // 2
        sites[empty, centre, centre, centre] = True
    inside = True if frustum is None else frustum
    padded = sites | dilate(sites, padding_kernel) & inside
    encoder, below = {}, padded
    for stride in ENCODER_STRIDES:
        below = cells(below)
        encoder[stride] = below
    output = region & inside
    decoder, coarse = {}, encoder[16]
    for stride, kernel in zip(DECODER_STRIDES, prune_kernels[::-1], strict=True):
        keep = (dilate(output, kernel) & inside)[:, ::stride, ::stride, ::stride]
        fine = children(coarse, tuple(encoder[stride].shape[1:])) & keep
        coarse = fine | encoder[stride]
        decoder[stride] = coarse
    levels = [Level(sites, 1)] + [Level(encoder[s], s) for s in ENCODER_STRIDES]
    for fine, coarse in zip(levels, levels[1:]):
        fine.coarser = coarse
    return Sites(
        input=levels[0],
        encoder=dict(zip(ENCODER_STRIDES, levels[1:], strict=True)),
        decoder={s: Level(m, s) for s, m in decoder.items()},
        output=output,
    )
