"""Sparse 3D convolution on the levels of ``buol.models.sparse3d``, in plain PyTorch.

Two paths compute a convolution, chosen per geometry and dtype by ``use_pairs``. im2col: one
gather of the K neighbour rows per output site (``(N_dst, K * C_in)``, zero rows for inactive
neighbours) and one matrix product; its backward gathers the input gradient through the reverse
table. Per offset: for each kernel offset t, ``out[writes_t] += x[reads_t] @ W_t`` over the valid
pairs only; the output rows of one offset are unique, so each ``index_add_`` has one writer per
row. Both recompute their gathers in the backward instead of saving K times the activations,
and neither adds duplicate indices (``index_add_`` is serial on CPU and atomic on CUDA): the
op is deterministic on both.
"""

from __future__ import annotations

import torch
from torch import Tensor

from buol.models.sparse3d import Level, Pairs, neighbours, offset_rows, pairs

# Largest im2col buffer built at once (elements): bounds the transient memory of 5^3 kernels at
# paper scale (50k sites x 125 x 32 channels would be 400 MB in bfloat16 in one piece).
_CHUNK_ELEMENTS = 1 << 24


def _columns(rows: Tensor, table: Tensor):
    """Yield (start, columns) chunks of ``rows_padded[table].flatten(1)``.

    rows: (N_in, C) (the zero row N_in is appended here); table: (N_out, K) in [0, N_in].
    Each chunk is (n, K * C) for the output rows start .. start + n.
    """
    padded = torch.cat([rows, rows.new_zeros(1, rows.shape[1])])
    step = max(1, _CHUNK_ELEMENTS // max(1, table.shape[1] * rows.shape[1]))
    for start in range(0, len(table), step):
        part = table[start:start + step]
        yield start, padded.index_select(0, part.reshape(-1)).view(len(part), -1)


def _gather_mm(rows: Tensor, table: Tensor, weight: Tensor) -> Tensor:
    """``rows_padded[table].flatten(1) @ weight``: (N_out, C_out) for weight (K * C, C_out)."""
    chunks = [cols @ weight for _, cols in _columns(rows, table)]
    if len(chunks) == 1:
        return chunks[0]
    return torch.cat(chunks) if chunks else rows.new_zeros(0, weight.shape[1])


def _weight_grad(rows: Tensor, table: Tensor, grad: Tensor) -> Tensor:
    """``rows_padded[table].flatten(1).T @ grad``: (K * C_in, C_out)."""
    out = grad.new_zeros(table.shape[1] * rows.shape[1], grad.shape[1])
    for start, cols in _columns(rows, table):
        out += cols.t() @ grad[start:start + len(cols)]
    return out


def _compute_dtype(x: Tensor) -> torch.dtype:
    device = x.device.type
    if torch.is_autocast_enabled(device):
        return torch.get_autocast_dtype(device)
    return x.dtype


class _SparseConv(torch.autograd.Function):
    """y = gather(x, nbr) @ W; saves x and the tables, not the K-times-larger columns."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, nbr: Tensor, rev: Tensor) -> Tensor:
        dtype = _compute_dtype(x)
        k, c_in, c_out = nbr.shape[1], x.shape[1], weight.shape[0]
        with torch.autocast(x.device.type, enabled=False):
            xc = x.to(dtype)
            # (C_out, C_in, k, k, k) -> (k, k, k, C_in, C_out): the offset order of ``nbr``
            w = weight.to(dtype).permute(2, 3, 4, 1, 0).reshape(k * c_in, c_out)
            y = _gather_mm(xc, nbr, w)
        ctx.save_for_backward(xc, w, nbr, rev)
        ctx.dtypes, ctx.weight_shape = (x.dtype, weight.dtype), weight.shape
        return y

    @staticmethod
    def backward(ctx, grad: Tensor):
        xc, w, nbr, rev = ctx.saved_tensors
        k, c_in, c_out = nbr.shape[1], xc.shape[1], w.shape[1]
        grad = grad.to(xc.dtype).contiguous()
        grad_x = grad_w = None
        with torch.autocast(xc.device.type, enabled=False):
            if ctx.needs_input_grad[0]:
                # dX[j] = sum_t dY[rev[j, t]] @ W_t^T, W_t^T = (C_out, C_in) per offset
                w_rev = w.view(k, c_in, c_out).transpose(1, 2).reshape(k * c_out, c_in)
                grad_x = _gather_mm(grad, rev, w_rev).to(ctx.dtypes[0])
            if ctx.needs_input_grad[1]:
                grad_w = _weight_grad(xc, nbr, grad).view(*ctx.weight_shape[2:], c_in, c_out)
                grad_w = grad_w.permute(4, 3, 0, 1, 2).to(ctx.dtypes[1])
        return grad_x, grad_w, None, None


def _accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    # Per-offset partial sums add up K times: keep them in float32 under bf16/fp16 autocast.
    return torch.float32 if dtype in (torch.bfloat16, torch.float16) else dtype


def _scatter_mm(x: Tensor, w: Tensor, reads: list[Tensor], writes: list[Tensor],
                identity: int | None, n_out: int) -> Tensor:
    """out[writes_t] += x[reads_t] @ w[t] for each offset t: (N_out, C_out) for w (K, C, C_out)."""
    acc = _accumulation_dtype(x.dtype)
    if identity is not None:
        out = (x @ w[identity]).to(acc)
    else:
        out = x.new_zeros(n_out, w.shape[2], dtype=acc)
    for t, (read, write) in enumerate(zip(reads, writes, strict=True)):
        if len(read):
            out.index_add_(0, write, (x.index_select(0, read) @ w[t]).to(acc))
    return out.to(x.dtype)


class _PairConv(torch.autograd.Function):
    """y = sum_t scatter(gather(x, reads_t) @ W_t, writes_t): only the valid pairs are read and
    multiplied. Saves x and W; the per-offset gathers are recomputed in the backward."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, table: Pairs) -> Tensor:
        dtype = _compute_dtype(x)
        k, c_in, c_out = weight[0, 0].numel(), x.shape[1], weight.shape[0]
        with torch.autocast(x.device.type, enabled=False):
            xc = x.to(dtype)
            # (C_out, C_in, k, k, k) -> (k^3, C_in, C_out): the offset order of the pairs
            w = weight.to(dtype).permute(2, 3, 4, 1, 0).reshape(k, c_in, c_out)
            y = _scatter_mm(xc, w, table.reads, table.writes, table.identity, table.sizes[1])
        ctx.save_for_backward(xc, w)
        ctx.table, ctx.dtypes, ctx.weight_shape = table, (x.dtype, weight.dtype), weight.shape
        return y

    @staticmethod
    def backward(ctx, grad: Tensor):
        xc, w = ctx.saved_tensors
        table = ctx.table
        grad = grad.to(xc.dtype).contiguous()
        need_x, need_w = ctx.needs_input_grad[:2]
        acc = _accumulation_dtype(xc.dtype)
        with torch.autocast(xc.device.type, enabled=False):
            # dX[reads_t] += dY[writes_t] @ W_t^T and dW_t = X[reads_t]^T @ dY[writes_t]: one
            # gather of dY per offset serves both.
            grad_x = grad_w = None
            if need_x:
                if table.identity is not None:
                    grad_x = (grad @ w[table.identity].t()).to(acc)
                else:
                    grad_x = grad.new_zeros(table.sizes[0], w.shape[1], dtype=acc)
            if need_w:
                grad_w = w.new_zeros(w.shape, dtype=acc)
                if table.identity is not None:
                    grad_w[table.identity] = xc.t() @ grad
            for t, (read, write) in enumerate(zip(table.reads, table.writes, strict=True)):
                if not len(read):
                    continue
                rows = grad.index_select(0, write)
                if need_x:
                    grad_x.index_add_(0, read, (rows @ w[t].t()).to(acc))
                if need_w:
                    grad_w[t] = xc.index_select(0, read).t() @ rows
            if need_x:
                grad_x = grad_x.to(ctx.dtypes[0])
            if need_w:
                grad_w = grad_w.view(*ctx.weight_shape[2:], *w.shape[1:])
                grad_w = grad_w.permute(4, 3, 0, 1, 2).to(ctx.dtypes[1])
        return grad_x, grad_w, None


# The per-offset path pays a gather, a product and a scatter per kernel offset, im2col pays
# gathering and multiplying the inactive neighbours' zero rows. Measured on 2 shared CPU cores
# (``benchmarks/sparse_conv.py`` and layer replays of the 64^3 and 256^3 site sets, float32):
# with one thread per offset wins 1.3-3.5x once an offset has ~4k valid pairs, and loses below
# ~2k; with two threads on a loaded machine its many short parallel calls stall and im2col wins
# 2-5x even at 55k pairs per offset. Under bfloat16 autocast its K small bf16 products and their
# float32 accumulation lose to im2col's one GEMM: one thread, a whole 3D training step at the
# CPU default took 1.11-1.26x as long for BUOL and 1.12-1.20x for BU (``benchmarks/model3d.py
# --compare paths --bf16``, two runs; in float32 1.06x / 0.96x, even). On CUDA it is unmeasured,
# so im2col stays the default there.
PAIR_MIN_ROWS = 4096
PAIR_MAX_THREADS = 1
PAIR_DTYPES = (torch.float32, torch.float64)


def use_pairs(rows_per_offset: float, device: torch.device,
              dtype: torch.dtype = torch.float32) -> bool:
    """Whether a convolution runs per offset (``_PairConv``) rather than as one im2col GEMM,
    given its mean number of valid (input, output) pairs per kernel offset and the dtype it
    computes in (the autocast dtype under autocast)."""
    return (device.type == "cpu" and torch.get_num_threads() <= PAIR_MAX_THREADS
            and dtype in PAIR_DTYPES and rows_per_offset >= PAIR_MIN_ROWS)


def _choose(src: Level, dst: Level, geometry: tuple[int, int, int, int],
            dtype: torch.dtype) -> Pairs | tuple:
    """The cached tables of the path ``use_pairs`` picks for this convolution geometry."""
    key = ("path", id(src), *geometry, dtype)
    if key not in dst.tables:
        rows = offset_rows(src, dst, *geometry)
        per_offset = int((rows >= 0).sum()) / rows.shape[1]
        dst.tables[key] = "pairs" if use_pairs(per_offset, rows.device, dtype) else "im2col"
        build = pairs if dst.tables[key] == "pairs" else neighbours
        build(src, dst, *geometry, rows=rows)
    if dst.tables[key] == "pairs":
        return pairs(src, dst, *geometry)
    return neighbours(src, dst, *geometry)


def conv(rows: Tensor, src: Level, dst: Level, weight: Tensor, bias: Tensor | None, *,
         stride: int = 1, padding: int = 0, dilation: int = 1, path: str = "auto") -> Tensor:
    """Sparse ``F.conv3d``: (N_src, C_in) rows of ``src`` -> (N_dst, C_out) rows of ``dst``.

    weight: (C_out, C_in, k, k, k) as in ``nn.Conv3d`` (cubic, odd or 1); the arguments mean
    what they mean for ``F.conv3d``. A 1^3 stride-1 convolution on one level is a matrix product.
    ``path``: "pairs" (per kernel offset, valid pairs only), "im2col" (one gather of all K
    neighbours and one GEMM) or "auto" (``use_pairs``); all give the same result up to rounding.
    """
    if path not in ("auto", "pairs", "im2col"):
        raise ValueError(f"sparse3d_conv.conv: path is 'auto', 'pairs' or 'im2col', got {path!r}")
    kernel = weight.shape[2]
    geometry = (kernel, stride, padding, dilation)
    if kernel == 1 and stride == 1 and src is dst:
        out = rows @ weight.view(weight.shape[0], -1).t().to(rows.dtype)
    else:
        if path == "auto":
            tables = _choose(src, dst, geometry, _compute_dtype(rows))
        else:
            tables = (pairs if path == "pairs" else neighbours)(src, dst, *geometry)
        if isinstance(tables, Pairs):
            out = _PairConv.apply(rows, weight, tables)
        else:
            out = _SparseConv.apply(rows, weight, *tables)
    return out if bias is None else out + bias.to(out.dtype)
