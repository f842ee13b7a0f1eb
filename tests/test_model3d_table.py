"""The declared key table of the released 3D network (``buol.official.table3d``)."""

from __future__ import annotations

import math

import pytest
import torch

from buol.official.relayout import LAYOUTS
from buol.official.table3d import rows3d, shapes3d, table3d

# Counted in chtsy/buol's model (issue text of the converter): bb3d 8.32 M, bu3d 12.94 M; the
# whole released state dict 975 entries and 121,760,967 parameters (BN running statistics aside).
BB3D, BU3D, ENTRIES, PARAMETERS = 8_315_088, 12_937_280, 975, 121_760_967


def test_table3d_counts_match_the_official_network():
    rows = rows3d()
    assert len(rows) == 260 and len({e.official for e, _ in rows}) == 260
    size = {p: sum(math.prod(s) for e, s in rows if e.official.startswith(p)) for p in ("bb", "bu")}
    assert (size["bb"], size["bu"]) == (BB3D, BU3D)
    assert sum(1 for e in table3d() if e.official.startswith("bb3d.")) == 87
    assert all(e.layout in LAYOUTS for e in table3d())
    assert len({e.buol for e in table3d()}) == 260  # one buol key per released key


def test_table3d_and_table2d_cover_the_released_state_dict():
    from buol.models.model2d import PAPER_KWARGS, Model2D
    from buol.official.table2d import SOBEL_KEY, sobel_kernel, table2d

    rows2d = table2d()
    state = Model2D(**PAPER_KWARGS).state_dict()
    statistic = ("running_mean", "running_var", "num_batches_tracked")
    total = sum(
        sobel_kernel().numel()
        if e.official == SOBEL_KEY
        else state[e.buol[len("model2d.") :]].numel()
        for e in rows2d
        if not e.official.endswith(statistic)
    )
    total += sum(math.prod(s) for s in shapes3d().values())
    assert len(rows2d) + len(table3d()) == ENTRIES
    assert total == PARAMETERS
    assert not {e.official for e in rows2d} & set(shapes3d())


@pytest.mark.parametrize(
    "layout,buol_shape",
    [
        ("me_kernel", (5, 3, 3, 3, 3)),
        ("me_kernel", (5, 3, 1, 1, 1)),
        ("me_transposed", (3, 5, 4, 4, 4)),
        ("me_vector", (7,)),
    ],
)
def test_relayouts_are_inverse_and_follow_me_offset_order(layout, buol_shape):
    to_buol, to_official = LAYOUTS[layout]
    t = torch.randn(buol_shape)
    if layout == "me_kernel":
        k = buol_shape[2]
        official = (
            (buol_shape[1], buol_shape[0]) if k == 1 else (k**3, buol_shape[1], buol_shape[0])
        )
    elif layout == "me_transposed":
        official = (64, buol_shape[0], buol_shape[1])
    else:
        official = (1, buol_shape[0])
    me = to_official(t, torch.Size(official))
    assert me.shape == official
    torch.testing.assert_close(to_buol(me, torch.Size(buol_shape)), t, rtol=0, atol=0)
    if len(buol_shape) == 5 and buol_shape[2] > 1:  # ME index a0 + k a1 + k^2 a2: axis 0 fastest
        k = buol_shape[2]
        for a0, a1, a2 in [(1, 0, 0), (0, 2, 1), (2, 1, 0)][:k]:
            index = a0 + k * a1 + k * k * a2
            w = t[:, :, a0, a1, a2]  # (out, in) or (in, out)
            expect = w.t() if layout == "me_kernel" else w
            torch.testing.assert_close(me[index], expect, rtol=0, atol=0)


def test_paper_scale_model3d_maps_one_to_one_onto_the_table():
    from buol.models.model3d import PAPER_SCALE, Model3D

    model = Model3D(**PAPER_SCALE, center_head=True)
    size = lambda *mods: sum(p.numel() for m in mods for p in m.parameters())  # noqa: E731
    # the official bb3d (stem + ResNet-18) and bu3d (three predictors) parameter counts
    assert size(model.stem, model.encoder) == BB3D
    assert size(model.decoders, model.heads) == BU3D
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    rows = rows3d()
    assert set(state) == {e.buol for e, _ in rows}  # no buffer, nothing missing or extra
    for entry, shape in rows:
        to_buol, to_official = LAYOUTS[entry.layout]
        tensor = state[entry.buol]
        official = to_official(tensor, torch.Size(shape))
        assert tuple(official.shape) == shape, entry
        assert torch.equal(to_buol(official, tensor.shape), tensor), entry
    # control: without the official center3d head the table has keys the model lacks
    plain = Model3D(**PAPER_SCALE).state_dict()
    assert len(plain) == len(state) - 7
