"""The 3D model's semantic prior reads the lifted semantics only in the visible band."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from buol.classes import NUM_LOGITS
from buol.geometry import FRONT3D_INTRINSICS
from buol.models.lifting import Lifting
from buol.models.model3d import Model3D

CHAIR, WALL = 3, 10
GRID = dict(grid_size=32, voxel_size=0.24, num_planes=25)  # a 7.68 m cube, planes of 24 cm
SMALL = dict(
    stem_channels=4,
    encoder_channels=(4, 4, 4, 4),
    decoder_channels=(4, 4, 4),
    skip_channels=(4, 4, 4),
    dropout=0.0,
)  # two passes must match


def _lift(mode: str) -> tuple[dict, Lifting]:
    """A chair seen everywhere at 2 m; BUOL lifts it up to the end of the frustum."""
    camera = FRONT3D_INTRINSICS.rescale(16, 12)
    k = torch.tensor(camera.matrix(), dtype=torch.float32)
    semantic = torch.full((1, NUM_LOGITS, 12, 16), -10.0)
    semantic[:, CHAIR] = 10.0
    lifting = Lifting(mode=mode, surface_band=1, far_bound="frustum", **GRID)
    lifted = lifting(
        depth=torch.full((1, 12, 16), 2.0),
        intrinsic=k,
        semantic2d=semantic,
        occupancy2d=torch.zeros(1, GRID["num_planes"], 12, 16),
    )
    return lifted, lifting


def _prior(lifted: dict, fusion: str, region: str) -> torch.Tensor:
    """(B, C, g, g, g) logits with the prior minus those without it (same weights)."""
    torch.manual_seed(0)
    model = Model3D(fusion=fusion, semantic_prior=True, prior_region=region, **SMALL).train()
    with_prior = model(lifted)["semantic3d"]
    model.semantic_prior = False
    return with_prior - model(lifted)["semantic3d"]


def _behind(lifted: dict, lifting: Lifting, size: int, beyond: float) -> torch.Tensor:
    """(size,)^3 bool stride-2 cells whose voxels are all lifted and > ``beyond`` m deep."""
    g = GRID["grid_size"]
    depth = torch.zeros(g**3)
    proj = lifting.grid(torch.tensor(FRONT3D_INTRINSICS.rescale(16, 12).matrix()), 16, 12)
    depth[proj.projection.voxel] = proj.projection.depth
    deep = (depth.view(1, 1, g, g, g) > beyond) & lifted["mask"][:, None]
    every = -torch.nn.functional.max_pool3d(-deep.float(), 2)[0, 0] > 0.5  # min-pool
    return every[:size, :size, :size]


def test_no_thing_prior_behind_the_surface_under_buol():
    lifted, lifting = _lift("occupancy")
    assert lifted["band"].sum() < lifted["mask"].sum()  # BUOL lifts far more than the band
    assert torch.equal(lifted["band"] & ~lifted["mask"], torch.zeros_like(lifted["band"]))
    prior = _prior(lifted, "hadamard", "band")
    behind = _behind(lifted, lifting, prior.shape[-1], 2.0 + 0.5)
    assert behind.sum() > 20
    gap = prior[0, CHAIR] - prior[0, WALL]
    assert gap[behind].abs().max() < 1e-5  # no class preferred behind the surface
    # Near the surface the chair is preferred (the prior is on where it should be).
    assert gap.max() > 5.0
    # The earlier behaviour: the whole lifted region carried the chair prior (~7 nats).
    old = _prior(lifted, "hadamard", "lifted")
    assert (old[0, CHAIR] - old[0, WALL])[behind].min() > 5.0


def test_bu_band_prior_equals_the_whole_lifted_region():
    """In the surface mode the band is the lifted region: BU's prior is unchanged. Both regions
    add the log of the lifted semantics average-pooled to the stride-2 grid (written out here),
    and a band thinner than the lifted region moves the band prior only."""
    lifted, _ = _lift("surface")
    assert torch.equal(lifted["band"], lifted["mask"])
    pooled = F.avg_pool3d(lifted["semantic"] * lifted["mask"][:, None], 2)  # (1, C, 16, 16, 16)
    expected = torch.log(pooled.clamp_min(1e-3))
    assert expected[0, CHAIR].std() > 0.1  # partly lifted cells: the pooling is seen
    for region in ("band", "lifted"):
        torch.testing.assert_close(_prior(lifted, "concat", region), expected, msg=region)
    # Control: a band of every other depth slice of the lifted region.
    even = (torch.arange(GRID["grid_size"]) % 2 == 0).view(1, 1, 1, -1)
    thin = {**lifted, "band": lifted["mask"] & even}
    assert (_prior(thin, "concat", "band") - expected).abs().max() > 0.5
    torch.testing.assert_close(_prior(thin, "concat", "lifted"), expected)


def test_band_prior_needs_the_band():
    lifted, _ = _lift("surface")
    del lifted["band"]
    with pytest.raises(ValueError, match="band"):
        _prior(lifted, "concat", "band")
    with pytest.raises(ValueError, match="prior_region"):
        Model3D(prior_region="all")  # type: ignore[arg-type]


def test_log_prior_from_the_cells_equals_the_dense_pooling():
    from buol.models.prior3d import log_prior as _log_prior

    g = torch.Generator().manual_seed(0)
    semantic = torch.rand(2, 13, 16, 16, 16, generator=g).softmax(1)
    where = torch.rand(2, 16, 16, 16, generator=g) < 0.1
    for size in ((8, 8, 8), (5, 5, 5)):  # the cell path (exact halving) and the general one
        pooled = torch.nn.functional.adaptive_avg_pool3d(semantic * where[:, None], size)
        expected = torch.log(pooled.clamp_min(1e-3))
        torch.testing.assert_close(_log_prior(semantic, where, torch.Size(size)), expected)
