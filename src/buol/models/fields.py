"""One forward for the three backends of the 3D network: dense, masked dense and sparse.

The blocks of ``blocks3d`` and ``decoder3d`` apply their layers through ``apply``. On a plain
``Tensor`` every op is the ordinary dense one, so the dense network is unchanged. On a
``Field`` the same layers follow the official sparse semantics (``sites3d``): activations exist
only on the sites of their level and normalisation statistics are taken over those sites.

- ``Field(sparse=True)``: ``data`` is (N, C) rows, one per site, computed by gather-GEMM
  (``sparse3d``); the work scales with the sites.
- ``Field(sparse=False)``: ``data`` is a dense (B, C, d, h, w) volume, zeroed off the sites after
  every layer (the *masked* reference: ordinary dense convolutions over the whole grid). The
  sparse network equals it on the sites (``tests/test_sparse_network.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from buol.models import sparse3d, sparse3d_conv
from buol.models.ops3d import conv_transpose
from buol.models.sites3d import Sites
from buol.models.sparse3d import Level


@dataclass(eq=False)
class Field:
    """Features on the sites of one level: (N, C) rows (``sparse``) or a masked volume."""

    data: Tensor
    level: Level
    sites: Sites
    sparse: bool

    def like(self, data: Tensor, level: Level | None = None) -> Field:
        return Field(data, self.level if level is None else level, self.sites, self.sparse)

    def to_dense(self, fill: float = 0.0) -> Tensor:
        """(B, C, d, h, w) volume of the level, ``fill`` off the sites."""
        if self.sparse:
            return self.level.densify(self.data, fill)
        return torch.where(self.level.mask[:, None], self.data, self.data.new_tensor(fill))


def field_of(volume: Tensor, sites: Sites, *, sparse: bool) -> Field:
    """The stride-1 input field of a (B, C, G, G, G) lifted volume (its values at the sites)."""
    level = sites.input
    if sparse:
        return Field(level.rows_of(volume), level, sites, True)
    return Field(volume * level.mask[:, None], level, sites, False)


def apply(layer: nn.Module, x: Tensor | Field) -> Tensor | Field:
    """``layer(x)``, with the site semantics when ``x`` is a ``Field``."""
    if not isinstance(x, Field):
        return layer(x)
    if isinstance(layer, nn.Sequential):
        for sub in layer:
            x = apply(sub, x)
        return x
    if isinstance(layer, nn.Conv3d):
        return conv(layer, x)
    if isinstance(layer, nn.BatchNorm3d | nn.InstanceNorm3d):
        return (
            x.like(_norm_rows(layer, x.data, x.level))
            if x.sparse
            else x.like(x.level.densify(_norm_rows(layer, x.level.rows_of(x.data), x.level)))
        )
    if isinstance(layer, nn.ReLU):
        return x.like(F.relu(x.data))
    if isinstance(layer, nn.Dropout):
        return dropout(layer, x)
    if isinstance(layer, nn.Identity):
        return x
    return layer(x)  # a block with a field-aware forward


def conv(layer: nn.Conv3d, x: Field) -> Field:
    """A convolution: stride 1 stays on the level (submanifold), stride 2 goes to ``coarser``."""
    stride = layer.stride[0]
    if stride not in (1, 2):
        raise ValueError(f"site convolutions take stride 1 or 2, got {stride}")
    dst = x.level if stride == 1 else x.level.coarser
    if dst is None:
        raise ValueError(f"no level below stride {x.level.stride} for a stride-2 convolution")
    if not x.sparse:
        return x.like(layer(x.data) * dst.mask[:, None], dst)
    rows = sparse3d_conv.conv(
        x.data,
        x.level,
        dst,
        layer.weight,
        layer.bias,
        stride=stride,
        padding=layer.padding[0],
        dilation=layer.dilation[0],
    )
    return x.like(rows, dst)


def _norm_rows(layer: nn.Module, rows: Tensor, level: Level) -> Tensor:
    """Batch norm over all sites of the batch, or instance norm over each frame's sites."""
    if isinstance(layer, nn.BatchNorm3d):
        return _batch_norm_rows(layer, rows)
    x = _wide(rows)
    parts = []
    for part in x.split(level.counts.tolist()):  # rows are frame-major
        if len(part):
            mean, var = part.mean(0), part.var(0, unbiased=False)
            part = (part - mean) * torch.rsqrt(var + layer.eps)
        parts.append(part)
    return _affine(layer, torch.cat(parts)).to(rows.dtype)


def _batch_norm_rows(layer: nn.BatchNorm3d, rows: Tensor) -> Tensor:
    """``layer`` on (N, C) rows with ``nn.BatchNorm``'s rules: batch statistics in training
    (the biased variance normalises, the unbiased one enters the running average), running
    statistics in eval.

    Computed with row reductions: ``F.batch_norm`` on (N, C) rows took a fifth of a sparse
    training step (8 ms a call at 12k rows, measured), a (1, C, N, 1, 1) view of them ~10x more.
    """
    x = _wide(rows)
    if layer.training or layer.running_mean is None:
        if layer.training and len(x) < 2:
            raise ValueError(f"batch norm in training needs more than 1 site, got {len(x)}")
        mean, var = x.mean(0), x.var(0, unbiased=False)
        if layer.training and layer.track_running_stats:
            with torch.no_grad():
                layer.num_batches_tracked.add_(1)
                momentum = layer.momentum or 1.0 / float(layer.num_batches_tracked)
                layer.running_mean.lerp_(mean, momentum)
                layer.running_var.lerp_(var * (len(x) / (len(x) - 1)), momentum)
    else:
        mean, var = layer.running_mean, layer.running_var
    return _affine(layer, (x - mean) * torch.rsqrt(var + layer.eps)).to(rows.dtype)


def _wide(rows: Tensor) -> Tensor:
    """Statistics of half-precision rows (bf16 autocast) in float32; others as they are."""
    return rows.float() if rows.dtype in (torch.float16, torch.bfloat16) else rows


def _affine(layer: nn.Module, x: Tensor) -> Tensor:
    return x * layer.weight + layer.bias if layer.affine else x


def dropout(layer: nn.Dropout, x: Field) -> Field:
    """Element-wise dropout of the site features (``MinkowskiDropout`` is ``nn.Dropout`` on the
    (N, C) rows); the masked backend draws the same (N, C) values and spreads them on its
    volume, so both agree."""
    if not layer.training or layer.p == 0:
        return x
    level = x.level
    keep = torch.rand(level.size, x.data.shape[1], device=x.data.device) >= layer.p
    keep = keep.to(x.data.dtype) / (1 - layer.p)
    return x.like(x.data * (keep if x.sparse else level.densify(keep)))


def cat(parts: list[Tensor | Field]) -> Tensor | Field:
    """Channel concatenation of fields on one level (or of tensors)."""
    if not isinstance(parts[0], Field):
        return torch.cat(parts, 1)
    return parts[0].like(torch.cat([p.data for p in parts], 1))


def transposed(weight: Tensor, x: Field, dst: Level) -> Field:
    """The k4 stride-2 transposed convolution (``decoder3d.TransposedConv3d``) from the level of
    ``x`` onto the finer level ``dst``; weight (C_in, C_out, 4, 4, 4).

    Every site of ``dst`` gets the sum over its active coarse cells, so a site with none (an
    encoder site the upsampling did not reach) starts at zero, as in ``sparse_cat_union``."""
    if not x.sparse:
        out = conv_transpose(x.data, weight, dst.mask.shape[1:])
        return x.like(out * dst.mask[:, None], dst)
    rows = x.data
    padded = torch.cat([rows, rows.new_zeros(1, rows.shape[1])])
    w = weight.to(rows.dtype) if not torch.is_autocast_enabled(rows.device.type) else weight
    parts, order = [], []
    for sites, table, taps in sparse3d.transposed_rows(dst, x.level):
        cols = padded.index_select(0, table.reshape(-1)).view(len(sites), -1)  # (N_c, 8 C_in)
        w_c = w[:, :, taps[:, 0], taps[:, 1], taps[:, 2]].permute(2, 0, 1)  # (8, C_in, C_out)
        parts.append(cols @ w_c.reshape(-1, w.shape[1]))
        order.append(sites)
    out = torch.cat(parts) if parts else rows.new_zeros(0, weight.shape[1])
    inverse = torch.empty_like(torch.cat(order)) if order else torch.zeros(0, dtype=torch.long)
    if order:
        inverse[torch.cat(order)] = torch.arange(len(inverse), device=inverse.device)
    return x.like(out[inverse], dst)


def embed(x: Tensor | Field, like: Tensor | Field) -> Tensor | Field:
    """Put a field on the level of ``like`` (a superset of its sites), zero on the new ones."""
    if not isinstance(x, Field):
        return x
    if not x.sparse:
        return x.like(x.data, like.level)
    rows = x.data.new_zeros(like.level.size, x.data.shape[1])
    rows = rows.index_copy(0, sparse3d.embed_rows(x.level, like.level), x.data)
    return x.like(rows, like.level)


def frame_mean(x: Tensor | Field) -> Tensor:
    """(B, C, 1, 1, 1) mean over each frame's voxels (tensor) or sites (field)."""
    if not isinstance(x, Field):
        return x.mean(dim=(2, 3, 4), keepdim=True)
    if x.sparse:
        mean = sparse3d.frame_mean(x.data, x.level)
    else:
        mean = x.data.sum(dim=(2, 3, 4)) / x.level.counts.clamp_min(1).to(x.data.dtype)[:, None]
    return mean[:, :, None, None, None]


def broadcast(values: Tensor, like: Tensor | Field) -> Tensor | Field:
    """(B, C, 1, 1, 1) per-frame values spread over the voxels or sites of ``like``."""
    if not isinstance(like, Field):
        return values.expand(-1, -1, *like.shape[2:])
    if like.sparse:
        return like.like(values[:, :, 0, 0, 0][like.level.frame])
    return like.like(values * like.level.mask[:, None])


def add(x: Tensor | Field, y: Tensor | Field) -> Tensor | Field:
    return x + y if not isinstance(x, Field) else x.like(x.data + y.data)


def mul(x: Tensor | Field, y: Tensor | Field) -> Tensor | Field:
    return x * y if not isinstance(x, Field) else x.like(x.data * y.data)


def relu(x: Tensor | Field) -> Tensor | Field:
    return F.relu(x, inplace=True) if not isinstance(x, Field) else x.like(F.relu(x.data))
