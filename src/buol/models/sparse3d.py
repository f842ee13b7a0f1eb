"""Site sets of the sparse 3D network and their gather tables, in plain PyTorch, as the
official MinkowskiEngine network computes on them.

A ``Level`` is the set of active cells ("sites") of one lattice (grid stride s): their
coordinates, rows in a feature matrix (N, C) and an index grid that maps a cell to its row. A
convolution from level ``src`` to level ``dst`` computes outputs only at the sites of ``dst`` and
reads only the active sites of ``src``: a stride-1 convolution on one level is submanifold
(outputs on the input sites), a stride-2 one outputs on the given coarser level. With zeros off
the sites this equals ``F.conv3d`` of the densified input read at the output sites
(``tests/test_sparse3d.py`` checks it in float64, forward and gradients).

The convolution itself is ``buol.models.sparse3d_conv.conv``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor


@dataclass(eq=False)
class Level:
    """The active sites of one lattice of a batch.

    Attributes:
        mask: (B, d, h, w) bool, the active cells.
        stride: grid voxels per cell edge (1 = the full grid).
        coords: (N, 4) int64 (frame, i, j, k) of the sites, in the row order (frame-major).
        flat: (N,) int64 linear index of each site in ``mask``; ``cell`` within its frame.
        index: (B, d, h, w) int64 row of each cell, -1 where inactive.
        counts: (B,) int64 sites per frame.
        coarser: the level a stride-2 convolution from this one outputs on.
    """

    mask: Tensor
    stride: int
    coords: Tensor = field(init=False)
    flat: Tensor = field(init=False)
    cell: Tensor = field(init=False)
    index: Tensor = field(init=False)
    counts: Tensor = field(init=False)
    tables: dict = field(init=False, default_factory=dict)
    # The level a stride-2 convolution outputs on (set by ``sites3d.build_sites``).
    coarser: Level | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.mask.dim() != 4 or self.mask.dtype != torch.bool:
            raise ValueError(
                f"a level mask is (B, d, h, w) bool, got {tuple(self.mask.shape)} {self.mask.dtype}"
            )
        self.flat = self.mask.view(-1).nonzero()[:, 0]  # (N,) linear cell of each row
        self.coords = torch.stack(torch.unravel_index(self.flat, self.mask.shape), 1)
        self.index = torch.full((self.mask.numel(),), -1, dtype=torch.long, device=self.mask.device)
        self.index[self.flat] = torch.arange(len(self.flat), device=self.mask.device)
        self.index = self.index.view(self.mask.shape)
        self.counts = torch.bincount(self.coords[:, 0], minlength=self.mask.shape[0])
        self.cell = self.flat % self.mask[0].numel()

    @property
    def size(self) -> int:
        """Number of sites N."""
        return len(self.coords)

    @property
    def frame(self) -> Tensor:
        """(N,) int64 frame of each site."""
        return self.coords[:, 0]

    def rows_of(self, dense: Tensor) -> Tensor:
        """(B, C, d, h, w) volume -> (N, C) rows at the sites (a gather, no volume copy)."""
        return dense.flatten(2)[self.frame, :, self.cell]

    def densify(self, rows: Tensor, fill: float = 0.0) -> Tensor:
        """(N, C) rows -> contiguous (B, C, d, h, w) volume holding ``fill`` off the sites."""
        batch, *size = self.mask.shape
        out = rows.new_full((batch, rows.shape[1], self.mask[0].numel()), fill)
        out[self.frame, :, self.cell] = rows
        return out.view(batch, rows.shape[1], *size)

    def lookup(self, cells: Tensor) -> Tensor:
        """(..., 4) int64 (frame, i, j, k) -> (...) rows, -1 where inactive or outside."""
        shape = torch.tensor(self.mask.shape[1:], device=cells.device)
        inside = ((cells[..., 1:] >= 0) & (cells[..., 1:] < shape)).all(-1)
        safe = torch.where(inside[..., None], cells, torch.zeros_like(cells))
        rows = self.index[safe[..., 0], safe[..., 1], safe[..., 2], safe[..., 3]]
        return torch.where(inside, rows, torch.full_like(rows, -1))


def offset_rows(
    src: Level, dst: Level, kernel: int, stride: int, padding: int, dilation: int
) -> Tensor:
    """(N_dst, K) int64: the input row output site c reads through offset t, -1 where none.

    Built from linear cell indices per axis (broadcast over the kernel's three axes), so its
    largest temporaries are (N_dst, K) and not the (N_dst, K, 4) cells of a lookup.
    """
    device, size = dst.coords.device, src.mask.shape[1:]
    taps = torch.arange(kernel, device=device) * dilation
    pos = dst.coords[:, 1:, None] * stride - padding + taps  # (N_dst, 3, k) cell per axis
    inside = (pos >= 0) & (pos < torch.tensor(size, device=device)[:, None])
    i, j, k = pos.unbind(1)
    lin = (dst.frame[:, None] * size[0] + i)[:, :, None, None] * (size[1] * size[2])
    lin = lin + (j * size[2])[:, None, :, None] + k[:, None, None, :]
    ok = inside[:, 0, :, None, None] & inside[:, 1, None, :, None] & inside[:, 2, None, None, :]
    lin = lin.flatten(1).masked_fill_(~ok.flatten(1), 0)
    return src.index.view(-1)[lin].masked_fill_(~ok.flatten(1), -1)


def neighbours(
    src: Level,
    dst: Level,
    kernel: int,
    stride: int,
    padding: int,
    dilation: int,
    rows: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The im2col gather tables of a convolution from ``src`` to ``dst`` (cached on ``dst``).

    Output site c reads input cell ``c * stride - padding + o * dilation`` for each offset
    o in {0..kernel-1}^3, the cell ``F.conv3d`` reads with the same arguments.

    Returns:
        ``nbr`` (N_dst, K) int64 input rows (N_src for an inactive or outside cell, the zero row
        appended to the input) and ``rev`` (N_src, K) int64: the output row that reads input row
        j through offset t, N_dst where none does. K = kernel^3.
    """
    key = (id(src), kernel, stride, padding, dilation)
    if key in dst.tables:
        return dst.tables[key]
    device = dst.coords.device
    nbr = offset_rows(src, dst, kernel, stride, padding, dilation) if rows is None else rows
    read = nbr >= 0
    nbr = torch.where(read, nbr, torch.full_like(nbr, src.size))
    # Each (input, offset) pair is read by one output at most, so the scatter is a permutation
    # on the read pairs; the unread ones all land in the extra row N_src, dropped below.
    k = nbr.shape[1]
    rev = torch.full(((src.size + 1) * k,), dst.size, dtype=torch.long, device=device)
    taps = torch.arange(k, device=device)
    out_rows = torch.arange(dst.size, device=device)[:, None].expand_as(nbr)
    rev[torch.where(read, nbr * k + taps, src.size * k + taps)] = out_rows
    dst.tables[key] = (nbr, rev.view(-1, k)[:-1])
    return dst.tables[key]


@dataclass(eq=False)
class Pairs:
    """The (input row, output row) pairs of a convolution, grouped by kernel offset.

    Attributes:
        reads: per offset t, (P_t,) int64 input rows; ``writes``: the (P_t,) output rows that
            read them (each unique within one offset, so a scatter-add of one offset is a
            deterministic permutation).
        identity: the offset that maps every site to itself (submanifold centre), else None;
            its pairs are not listed: it is one plain matrix product.
        sizes: (N_src, N_dst); ``valid``: the fraction of the N_dst * K (output, offset) reads
            that hit an active input site.
    """

    reads: list[Tensor]
    writes: list[Tensor]
    identity: int | None
    sizes: tuple[int, int]
    valid: float


def pairs(
    src: Level,
    dst: Level,
    kernel: int,
    stride: int,
    padding: int,
    dilation: int,
    rows: Tensor | None = None,
) -> Pairs:
    """The per-offset pair lists of a convolution from ``src`` to ``dst`` (cached on ``dst``);
    ``rows``: its ``offset_rows`` table when already built."""
    key = ("pairs", id(src), kernel, stride, padding, dilation)
    if key in dst.tables:
        return dst.tables[key]
    if rows is None:
        rows = offset_rows(src, dst, kernel, stride, padding, dilation)
    table = rows.t()  # (K, N_dst)
    identity = None
    if src is dst and stride == 1 and padding % dilation == 0 and padding // dilation < kernel:
        centre = padding // dilation
        identity = (centre * kernel + centre) * kernel + centre
    read = table >= 0
    counts = read.sum(1).tolist()
    reads = list(table[read].split(counts))
    writes = list(read.nonzero()[:, 1].split(counts))
    if identity is not None:
        reads[identity] = writes[identity] = table.new_zeros(0)
    valid = sum(counts) / max(1, table.numel())
    dst.tables[key] = Pairs(reads, writes, identity, (src.size, dst.size), valid)
    return dst.tables[key]


def transposed_rows(fine: Level, coarse: Level) -> list[tuple[Tensor, Tensor, Tensor]]:
    """The gather tables of the k4 stride-2 transposed convolution from ``coarse`` to ``fine``
    (cached on ``fine``), one per parity class of the fine sites.

    Fine cell n reads coarse cell I through kernel offset a = n - 2I in {0..3} per axis
    (MinkowskiEngine's even-kernel rule, ``decoder3d.TransposedConv3d``): the two cells
    I = n // 2 - j, j in {0, 1}, with a = n % 2 + 2 j. Sites of one parity class (n % 2 per axis)
    share their 8 offsets.

    Returns:
        per class with sites: ``sites`` (N_c,) int64 fine rows, ``rows`` (N_c, 8) int64 coarse
        rows (N_coarse, the appended zero row, where inactive or outside) and ``taps`` (8, 3)
        int64 kernel offsets (a0, a1, a2) of the 8 columns.
    """
    key = ("transposed", id(coarse))
    if key in fine.tables:
        return fine.tables[key]
    device = fine.coords.device
    j = torch.tensor(
        [(j0, j1, j2) for j0 in (0, 1) for j1 in (0, 1) for j2 in (0, 1)], device=device
    )  # (8, 3)
    parity = fine.coords[:, 1:] % 2
    classes = (parity * torch.tensor([4, 2, 1], device=device)).sum(1)
    out = []
    for c in range(8):
        sites = (classes == c).nonzero()[:, 0]
        if not len(sites):
            continue
        coords = fine.coords[sites]
        cells = torch.cat(
            [coords[:, None, :1].expand(-1, 8, 1), coords[:, None, 1:] // 2 - j], 2
        )  # (N_c, 8, 4)
        rows = coarse.lookup(cells)
        rows = torch.where(rows < 0, torch.full_like(rows, coarse.size), rows)
        out.append((sites, rows, parity[sites[0]] + 2 * j))
    fine.tables[key] = out
    return out


def embed_rows(sub: Level, full: Level) -> Tensor:
    """(N_sub,) rows of ``full`` holding each site of ``sub`` (a subset of ``full``'s cells)."""
    key = ("embed", id(sub))
    if key not in full.tables:
        rows = full.lookup(sub.coords)
        if (rows < 0).any():
            raise ValueError("embed_rows: a site of the subset level is not active in the full one")
        full.tables[key] = rows
    return full.tables[key]


def frame_mean(rows: Tensor, level: Level) -> Tensor:
    """(N, C) -> (B, C) mean over each frame's sites (0 for a frame without sites)."""
    sums = torch.stack([part.sum(0) for part in rows.split(level.counts.tolist())])
    return sums / level.counts.clamp_min(1).to(rows.dtype)[:, None]
