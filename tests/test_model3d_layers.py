"""Each official 3D layer type against a naive loop of its MinkowskiEngine definition.

The loops read the weights in ME's own layout (``relayout.LAYOUTS``: a kernel is
(K^3, in, out), offset index ``a0 + K a1 + K^2 a2``, the first axis fastest; odd kernels centred
at ``a - K // 2``, even ones at ``a``), so they also check the re-layout of the converter.
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from buol.models import fields
from buol.models.blocks3d import INSTANCE_EPS, norm3d
from buol.models.decoder3d import ASPP3d, TransposedConv3d
from buol.models.ops3d import dilate
from buol.models.sites3d import build_sites
from buol.official.relayout import LAYOUTS


def _sites(batch: int = 2, grid: int = 16, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(batch, grid, grid, grid, generator=g) < 0.08
    return build_sites(mask, frustum=None, region=dilate(mask, 5), padding_kernel=3,
                       prune_kernels=(3, 5, 5))  # fmt: skip


def _me_kernel(weight: torch.Tensor) -> torch.Tensor:
    """An ``nn.Conv3d`` weight in ME's (K^3, in, out) layout."""
    k = weight.shape[2]
    return LAYOUTS["me_kernel"][1](weight, torch.Size((k**3, weight.shape[1], weight.shape[0])))


def _offset(t: int, k: int) -> tuple[int, int, int]:
    """ME's kernel offset of index t: first axis fastest, odd kernels centred."""
    a = (t % k, t // k % k, t // (k * k))
    return tuple(x - k // 2 for x in a) if k % 2 else a


def _naive_conv(rows, src, dst, w_me, k, stride, dilation):
    """out[c] = sum_t x[c * stride + offset_t * dilation] @ W_t over the active inputs."""
    out = torch.zeros(dst.size, w_me.shape[-1], dtype=rows.dtype)
    for r, (b, *c) in enumerate(dst.coords.tolist()):
        for t in range(k**3):
            cell = [ci * stride + o * dilation for ci, o in zip(c, _offset(t, k), strict=True)]
            row = int(src.lookup(torch.tensor([b, *cell]))) if min(cell) >= 0 else -1
            if row >= 0:
                out[r] += rows[row] @ w_me[t]
    return out


@pytest.mark.parametrize(("kernel", "stride", "dilation"), [(3, 1, 1), (5, 1, 1), (3, 1, 2),
                                                            (3, 2, 1), (1, 2, 1)])  # fmt: skip
def test_sparse_conv_is_me_convolution(kernel, stride, dilation):
    sites = _sites()
    src = sites.encoder[4]
    dst = src if stride == 1 else src.coarser
    conv = nn.Conv3d(3, 4, kernel, stride, dilation * (kernel // 2), dilation, bias=False).double()
    rows = torch.randn(src.size, 3, dtype=torch.float64)
    got = fields.apply(conv, fields.Field(rows, src, sites, True)).data
    w_me = _me_kernel(conv.weight.detach())
    if kernel == 1:  # 1^3 stride 2: (1, in, out)
        w_me = w_me.reshape(1, 3, 4)
    torch.testing.assert_close(got, _naive_conv(rows, src, dst, w_me, kernel, stride, dilation))


def _naive_transposed(rows, coarse, fine, w_me):
    """ME's k4 s2 transposed conv: coarse site I writes fine cell 2I + a through W_t, a = the
    offset of t (0..3 per axis); only the cells of ``fine`` are kept (the pruned ones and the
    cells outside the grid are dropped)."""
    out = torch.zeros(fine.size, w_me.shape[-1], dtype=rows.dtype)
    for r, (b, *i) in enumerate(coarse.coords.tolist()):
        for t in range(64):
            cell = [2 * ii + a for ii, a in zip(i, _offset(t, 4), strict=True)]
            row = int(fine.lookup(torch.tensor([b, *cell])))
            if row >= 0:
                out[row] += rows[r] @ w_me[t]
    return out


def test_transposed_conv_has_me_values_on_sparse_masked_and_dense():
    sites = _sites(grid=32, seed=1)
    coarse, fine = sites.encoder[8], sites.decoder[4]
    up = TransposedConv3d(3, 5).double()
    w_me = LAYOUTS["me_transposed"][1](up.weight.detach(), torch.Size((64, 3, 5)))
    rows = torch.randn(coarse.size, 3, dtype=torch.float64)
    like = fields.Field(None, sites.encoder[4], sites, True)
    sparse = up(fields.Field(rows, coarse, sites, True), like)
    assert sparse.level is fine
    naive = _naive_transposed(rows, coarse, fine, w_me)
    torch.testing.assert_close(sparse.data, naive)
    masked = up(fields.Field(coarse.densify(rows), coarse, sites, False), like)
    torch.testing.assert_close(masked.to_dense(), fine.densify(naive))
    # dense volumes: every cell is a site, the output cropped to the skip's grid
    volume = coarse.densify(rows)
    out = up(volume, torch.zeros(2, 1, 8, 8, 8))
    full = fields.Level(torch.ones(2, 8, 8, 8, dtype=torch.bool), 4)
    torch.testing.assert_close(out, full.densify(_naive_transposed(rows, coarse, full, w_me)))
    with pytest.raises(AssertionError):  # control: the footprint one fine cell back differs
        shifted = torch.zeros_like(out)
        shifted[:, :, :7, :7, :7] = out[:, :, 1:, 1:, 1:]
        torch.testing.assert_close(shifted, out)


def test_instance_norm_is_me_instance_norm_with_eps_1e8():
    sites = _sites(seed=2)
    level = sites.encoder[2]
    g = torch.Generator().manual_seed(3)
    # a channel of tiny spread: eps 1e-8 and torch's 1e-5 give different outputs
    rows = torch.randn(level.size, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [1.0, 1e-3, 10.0], dtype=torch.float64)  # fmt: skip
    norm = norm3d("instance", 3).double()
    nn.init.normal_(norm.weight)
    nn.init.normal_(norm.bias)
    assert norm.eps == INSTANCE_EPS == 1e-8
    got = fields.apply(norm, fields.Field(rows, level, sites, True)).data
    naive = torch.empty_like(rows)
    for b in range(2):
        for c in range(3):
            idx = [r for r, f in enumerate(level.frame.tolist()) if f == b]
            x = rows[idx, c]
            mean = sum(x.tolist()) / len(x)
            var = sum((v - mean) ** 2 for v in x.tolist()) / len(x)
            naive[idx, c] = (x - mean) / (var + 1e-8) ** 0.5 * norm.weight[c] + norm.bias[c]
    torch.testing.assert_close(got, naive.detach())
    norm.eps = 1e-5  # control
    assert not torch.allclose(fields.apply(norm, fields.Field(rows, level, sites, True)).data, got)


def test_aspp_dropout_is_element_wise_and_pooling_has_no_bias():
    aspp = ASPP3d(4, 6, rates=(1, 2), norm="instance", dropout=0.5)
    assert aspp.pooled[0].bias is None and isinstance(aspp.project[1], nn.Dropout)
    sites = _sites(seed=4)
    level = sites.encoder[4]
    torch.manual_seed(0)
    out = aspp(fields.Field(torch.randn(level.size, 4), level, sites, True)).data
    zero = out == 0
    frame0 = zero[level.frame == 0]
    # per channel some sites dropped and some kept within one frame: not channel dropout
    assert ((frame0.float().mean(0) > 0.2) & (frame0.float().mean(0) < 0.9)).all()


def _hand_sites(frustum=None):
    lifted = torch.zeros(1, 32, 32, 32, dtype=torch.bool)
    lifted[0, 16, 0, 0] = True  # stride 16: cell (1, 0, 0)
    region = torch.ones_like(lifted)  # nothing pruned but the grid (and the frustum)
    return build_sites(lifted, frustum=frustum, region=region, padding_kernel=1,
                       prune_kernels=(1, 1, 1))  # fmt: skip


def _box(size, *ranges):
    out = torch.zeros(1, size, size, size, dtype=torch.bool)
    out[0, ranges[0], ranges[1], ranges[2]] = True
    return out


def test_decoder_sites_by_hand():
    """Worked by hand from ME's rule: coarse I creates fine 2I .. 2I+3 per axis, cut to the grid,
    then joined with the encoder level."""
    sites = _hand_sites()
    # stride 8 (4^3): from I = (1, 0, 0): x 2..5 -> 2, 3; y, z 0..3; the encoder cell (2, 0, 0)
    assert torch.equal(sites.decoder[8].mask, _box(4, slice(2, 4), slice(0, 4), slice(0, 4)))
    # stride 4 (8^3): x from 2, 3 -> 4..9 -> 4..7; y, z from 0..3 -> 0..9 -> 0..7
    assert torch.equal(sites.decoder[4].mask, _box(8, slice(4, 8), slice(0, 8), slice(0, 8)))
    # stride 2 (16^3): x 8..17 -> 8..15; y, z 0..15
    assert torch.equal(sites.decoder[2].mask, _box(16, slice(8, 16), slice(0, 16), slice(0, 16)))


def test_decoder_sites_by_hand_keep_the_frustum_at_every_stride():
    frustum = torch.ones(1, 32, 32, 32, dtype=torch.bool)
    frustum[..., 12:] = False  # z >= 12 (full grid) is outside
    sites = _hand_sites(frustum)
    # read at the strided corner: stride 8 keeps z = 0 (0, 8 < 12 -> 0, 1), stride 4 z < 3,
    # stride 2 z < 6; region & frustum dilated by 1 (prune kernels 1) adds nothing
    assert torch.equal(sites.decoder[8].mask, _box(4, slice(2, 4), slice(0, 4), slice(0, 2)))
    assert torch.equal(sites.decoder[4].mask, _box(8, slice(4, 8), slice(0, 8), slice(0, 3)))
    assert torch.equal(sites.decoder[2].mask, _box(16, slice(8, 16), slice(0, 16), slice(0, 6)))
    torch.testing.assert_close(sites.output, frustum)
