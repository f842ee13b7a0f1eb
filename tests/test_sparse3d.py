"""Sparse 3D ops (buol.models.sparse3d, fields, sites3d) against dense references.

Each op must equal the dense op applied to the densified input (zeros off the sites), read at
the output sites, in float64, forward and gradients.
"""

from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from buol.models import fields, sparse3d, sparse3d_conv
from buol.models.ops3d import dilate
from buol.models.sites3d import build_sites, cells
from buol.models.sparse3d import Level


@pytest.fixture(autouse=True)
def _float64():
    """Every reference comparison here runs in float64 (restored after each test)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def _random_mask(batch: int, size: int, density: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(batch, size, size, size, generator=g) < density
    return mask


def _levels(stride: int, seed: int = 0) -> tuple[Level, Level]:
    """A random source level (frames of different densities, one empty) and its output level."""
    mask = torch.cat([_random_mask(1, 8, d, seed + i) for i, d in enumerate((0.3, 0.05, 0.0))])
    src = Level(mask, 1)
    dst = src if stride == 1 else Level(cells(mask), 2)
    return src, dst


@pytest.mark.parametrize("path", ["pairs", "im2col", "auto"])
@pytest.mark.parametrize(
    ("kernel", "stride", "dilation", "padding"),
    [
        (1, 1, 1, 0),
        (3, 1, 1, 1),
        (5, 1, 1, 2),
        (3, 1, 2, 2),
        (3, 1, 3, 3),
        (3, 2, 1, 1),
        (1, 2, 1, 0),
        (5, 2, 1, 2),
        (5, 1, 2, 4),
        (3, 1, 1, 0),
        (3, 1, 2, 1),
    ],
)
def test_conv_equals_dense_conv_at_the_sites(kernel, stride, dilation, padding, path):
    src, dst = _levels(stride)
    if stride == 2 and (8 + 2 * padding - dilation * (kernel - 1) - 1) // 2 + 1 != 4:
        pytest.skip("output lattice is not the coarser level")
    if stride == 1 and 2 * padding != dilation * (kernel - 1):
        dst = Level(
            src.mask[
                :,
                : 8 + 2 * padding - dilation * (kernel - 1),
                : 8 + 2 * padding - dilation * (kernel - 1),
                : 8 + 2 * padding - dilation * (kernel - 1),
            ].clone(),
            1,
        )
    g = torch.Generator().manual_seed(1)
    rows = torch.randn(src.size, 4, generator=g, requires_grad=True)
    weight = torch.randn(5, 4, kernel, kernel, kernel, generator=g, requires_grad=True)
    bias = torch.randn(5, generator=g, requires_grad=True)
    grad_out = torch.randn(dst.size, 5, generator=g)

    out = sparse3d_conv.conv(
        rows, src, dst, weight, bias, stride=stride, padding=padding, dilation=dilation, path=path
    )
    grads = torch.autograd.grad((out * grad_out).sum(), (rows, weight, bias))

    dense = F.conv3d(
        src.densify(rows), weight, bias, stride=stride, padding=padding, dilation=dilation
    )
    assert dense.shape[2:] == dst.mask.shape[1:]
    expected = dst.rows_of(dense)
    ref_grads = torch.autograd.grad((expected * grad_out).sum(), (rows, weight, bias))
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)
    for got, ref in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-11, atol=1e-11)


@pytest.mark.parametrize("path", ["pairs", "im2col"])
def test_conv_gradcheck_and_chunking(monkeypatch, path):
    src, dst = _levels(2, seed=3)
    rows = torch.randn(src.size, 2, requires_grad=True)
    weight = torch.randn(3, 2, 3, 3, 3, requires_grad=True)

    def fn(x, w):
        return sparse3d_conv.conv(x, src, dst, w, None, stride=2, padding=1, path=path)

    assert torch.autograd.gradcheck(fn, (rows, weight))
    whole = fn(rows, weight)
    monkeypatch.setattr(sparse3d_conv, "_CHUNK_ELEMENTS", 7)  # many small chunks
    torch.testing.assert_close(fn(rows, weight), whole, rtol=0, atol=1e-13)


@pytest.mark.parametrize("path", ["pairs", "im2col"])
def test_conv_on_an_empty_level_and_into_an_empty_level(path):
    empty = Level(torch.zeros(2, 8, 8, 8, dtype=torch.bool), 1)
    src, _ = _levels(1)
    weight = torch.randn(3, 4, 3, 3, 3, requires_grad=True)
    rows = torch.randn(0, 4, requires_grad=True)
    out = sparse3d_conv.conv(rows, empty, empty, weight, None, padding=1, path=path)
    assert out.shape == (0, 3)
    out.sum().backward()
    assert rows.grad.shape == (0, 4) and not weight.grad.any()
    # an active source read by no output site: zero gradients
    x = torch.randn(src.size, 4, requires_grad=True)
    out = sparse3d_conv.conv(
        x,
        src,
        Level(torch.zeros(3, 8, 8, 8, dtype=torch.bool), 1),
        weight,
        None,
        padding=1,
        path=path,
    )
    out.sum().backward()
    assert out.shape == (0, 3) and not x.grad.any()


def test_auto_path_follows_the_rule_builds_one_table_and_is_deterministic(monkeypatch):
    src, dst = _levels(2, seed=4)
    rows = torch.randn(src.size, 4, requires_grad=True)
    weight = torch.randn(5, 4, 3, 3, 3, requires_grad=True)
    table = sparse3d.pairs(Level(src.mask, 1), Level(dst.mask, 2), 3, 2, 1, 1)
    per_offset = table.valid * dst.size
    assert 0 < table.valid < 1
    results = {}
    for threshold, kind in ((per_offset - 1e-6, sparse3d.Pairs), (per_offset + 1e-6, tuple)):
        monkeypatch.setattr(sparse3d_conv, "PAIR_MIN_ROWS", threshold)
        monkeypatch.setattr(sparse3d_conv, "PAIR_MAX_THREADS", torch.get_num_threads())
        dst.tables.clear()
        runs = []
        for _ in range(2):
            out = sparse3d_conv.conv(rows, src, dst, weight, None, stride=2, padding=1)
            runs.append((out, *torch.autograd.grad(out.square().sum(), (rows, weight))))
        built = [v for v in dst.tables.values() if not isinstance(v, str)]
        assert len(built) == 1 and isinstance(built[0], kind)
        for first, second in zip(*runs, strict=True):  # bitwise equal reruns
            assert torch.equal(first, second)
        results[kind] = runs[0]
    for a, b in zip(*results.values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("autocast", "kind"), [(False, sparse3d.Pairs), (True, tuple)])
def test_auto_path_keeps_bfloat16_autocast_on_im2col(monkeypatch, autocast, kind):
    # Under bf16 autocast the per-offset path is slower (sparse3d_conv's measured rule), so
    # auto builds the im2col tables there even above the pair threshold.
    src, dst = _levels(2, seed=4)
    monkeypatch.setattr(sparse3d_conv, "PAIR_MIN_ROWS", 0)
    monkeypatch.setattr(sparse3d_conv, "PAIR_MAX_THREADS", torch.get_num_threads())
    rows = torch.randn(src.size, 4, dtype=torch.float32)
    weight = torch.randn(5, 4, 3, 3, 3, dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        out = sparse3d_conv.conv(rows, src, dst, weight, None, stride=2, padding=1)
    built = [v for v in dst.tables.values() if not isinstance(v, str)]
    assert len(built) == 1 and isinstance(built[0], kind)
    assert out.dtype == (torch.bfloat16 if autocast else torch.float32)
    reference = sparse3d_conv.conv(rows, src, dst, weight, None, stride=2, padding=1, path="pairs")
    torch.testing.assert_close(out.float(), reference, rtol=2e-2, atol=5e-2)


def test_pairs_list_exactly_the_valid_reads_of_the_neighbour_table():
    src, _ = _levels(1, seed=9)
    for kernel, padding, dilation in ((3, 1, 1), (5, 2, 1), (3, 2, 2), (3, 0, 1)):
        table = sparse3d.pairs(src, src, kernel, 1, padding, dilation)
        nbr, _ = sparse3d.neighbours(src, src, kernel, 1, padding, dilation)
        for t, (read, write) in enumerate(zip(table.reads, table.writes, strict=True)):
            if t == table.identity:
                assert torch.equal(nbr[:, t], torch.arange(src.size))
                continue
            (expected_write,) = (nbr[:, t] < src.size).nonzero(as_tuple=True)
            assert torch.equal(write, expected_write)
            assert torch.equal(read, nbr[expected_write, t])
        assert table.valid == pytest.approx(float((nbr < src.size).double().mean()))


@pytest.mark.parametrize("path", ["pairs", "im2col"])
def test_conv_under_bf16_autocast_is_close_to_float32(path):
    src, dst = _levels(1, seed=5)
    rows = torch.randn(src.size, 8, dtype=torch.float32)
    weight = torch.randn(8, 8, 3, 3, 3, dtype=torch.float32, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = sparse3d_conv.conv(rows, src, dst, weight, None, padding=1, path=path)
    assert out.dtype == torch.bfloat16
    out.float().sum().backward()
    assert weight.grad.dtype == torch.float32
    expected = dst.rows_of(F.conv3d(src.densify(rows), weight.detach(), padding=1))
    torch.testing.assert_close(out.float(), expected, rtol=0.05, atol=0.3)


def test_neighbour_tables_match_a_naive_loop():
    src, dst = _levels(2, seed=7)
    nbr, rev = sparse3d.neighbours(src, dst, 3, 2, 1, 1)
    offsets = list(itertools.product(range(3), repeat=3))
    for r, (b, i, j, k) in enumerate(dst.coords.tolist()):
        for t, (oi, oj, ok) in enumerate(offsets):
            cell = (2 * i - 1 + oi, 2 * j - 1 + oj, 2 * k - 1 + ok)
            inside = all(0 <= c < 8 for c in cell)
            row = int(src.index[(b, *cell)]) if inside else -1
            assert int(nbr[r, t]) == (row if row >= 0 else src.size)
            if row >= 0:
                assert int(rev[row, t]) == r
    assert int((rev < dst.size).sum()) == int((nbr < src.size).sum())


def test_upsample_embed_mean_and_norms_equal_their_masked_dense_forms():
    mask = _random_mask(3, 8, 0.2, 11)
    mask[2] = False
    mask[2, 3, 3, 3] = True  # a frame with one site
    sites = build_sites(
        mask, frustum=None, region=dilate(mask, 3), padding_kernel=3, prune_kernels=(3, 3, 3)
    )
    coarse, fine = sites.encoder[4], sites.decoder[2]
    g = torch.Generator().manual_seed(2)
    dense = coarse.densify(torch.randn(coarse.size, 3, generator=g))
    sparse = fields.Field(coarse.rows_of(dense), coarse, sites, True)
    masked = fields.Field(dense, coarse, sites, False)
    skip = fields.Field(
        sites.encoder[2].rows_of(torch.ones(3, 1, 4, 4, 4)), sites.encoder[2], sites, True
    )
    # the k4 stride-2 transposed conv goes through the stride-4 decoder level first
    weight = torch.randn(3, 3, 4, 4, 4, generator=g, dtype=torch.float64)
    up4 = fields.transposed(weight, sparse, sites.decoder[4])
    assert up4.level is sites.decoder[4]
    up_sparse = fields.transposed(weight, up4, fine)
    up_masked = fields.transposed(
        weight, fields.Field(up4.to_dense(), up4.level, sites, False), fine
    )
    up_dense = F.conv_transpose3d(up4.to_dense(), weight, stride=2)[:, :, :4, :4, :4]
    torch.testing.assert_close(up_sparse.to_dense(), up_dense * fine.mask[:, None])
    torch.testing.assert_close(up_masked.to_dense(), up_sparse.to_dense())
    embedded = fields.embed(skip, up_sparse)
    assert embedded.level is fine
    torch.testing.assert_close(embedded.to_dense(), sites.encoder[2].mask[:, None].double())

    mean = fields.frame_mean(sparse)[:, :, 0, 0, 0]
    for b in range(3):
        picked = dense[b].movedim(0, -1)[coarse.mask[b]]
        torch.testing.assert_close(mean[b], picked.mean(0))

    for norm in (nn.BatchNorm3d(3), nn.InstanceNorm3d(3, affine=True)):
        nn.init.normal_(norm.weight)
        nn.init.normal_(norm.bias)
        out_sparse = fields.apply(norm, sparse).to_dense()
        out_masked = fields.apply(norm, masked).to_dense()
        torch.testing.assert_close(out_sparse, out_masked)
        if isinstance(norm, nn.InstanceNorm3d):  # per-frame statistics over the sites
            b = 0
            x = dense[b].movedim(0, -1)[coarse.mask[b]]
            ref = (x - x.mean(0)) / torch.sqrt(x.var(0, unbiased=False) + norm.eps)
            ref = ref * norm.weight + norm.bias
            torch.testing.assert_close(out_sparse[b].movedim(0, -1)[coarse.mask[b]], ref)


def test_sites_follow_the_official_rules():
    mask = torch.zeros(2, 16, 16, 16, dtype=torch.bool)
    mask[0, 4, 5:9, 6] = True  # frame 1 stays empty: one dummy site at the centre
    frustum = torch.ones_like(mask)
    frustum[:, :, :, 8:] = False
    region = dilate(mask, 3)
    sites = build_sites(
        mask, frustum=frustum, region=region, padding_kernel=3, prune_kernels=(3, 3, 3)
    )
    assert sites.input.counts.tolist() == [4, 1]
    assert bool(sites.input.mask[1, 8, 8, 8])
    # stride 2: cells of the lifted voxels and of their 3^3 padding inside the frustum
    padded = mask.clone()
    padded[1, 8, 8, 8] = True
    padded |= dilate(padded, 3) & frustum
    naive = torch.zeros(2, 8, 8, 8, dtype=torch.bool)
    for b, i, j, k in padded.nonzero().tolist():
        naive[b, i // 2, j // 2, k // 2] = True
    assert torch.equal(sites.encoder[2].mask, naive)
    for s in (4, 8, 16):
        assert torch.equal(sites.encoder[s].mask, cells(sites.encoder[s // 2].mask))
    for s in (8, 4, 2):  # decoder levels hold their encoder level, within the grown footprint
        dec, enc = sites.decoder[s].mask, sites.encoder[s].mask
        assert torch.equal(dec & enc, enc)
    grown = sites.decoder[2].mask & ~sites.encoder[2].mask  # created sites: within the frustum
    assert grown.any() and not (grown & ~frustum[:, ::2, ::2, ::2]).any()
    assert set(sites.counts()) == {"input", "enc2", "enc4", "enc8", "enc16", "dec8", "dec4", "dec2"}


def test_batch_norm_on_rows_follows_nn_batch_norm():
    mask = _random_mask(2, 8, 0.3, 13)
    level = Level(mask, 1)
    sites = build_sites(mask, frustum=None, region=mask, padding_kernel=1, prune_kernels=(1, 1, 1))
    rows = torch.randn(level.size, 3) * 2 + 1
    ours, ref = nn.BatchNorm3d(3), nn.BatchNorm1d(3)
    for momentum in (0.1, None):
        ours.momentum = ref.momentum = momentum
        for train in (True, True, False):
            ours.train(train)
            ref.train(train)
            got = fields.apply(ours, fields.Field(rows, level, sites, True)).data
            torch.testing.assert_close(got, ref(rows))
            torch.testing.assert_close(ours.running_mean, ref.running_mean)
            torch.testing.assert_close(ours.running_var, ref.running_var)
            assert int(ours.num_batches_tracked) == int(ref.num_batches_tracked)
