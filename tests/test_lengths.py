"""Physical lengths in metres -> voxels / planes (buol.geometry.lengths) and the configs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from buol.data.targets2d import dilate
from buol.geometry import FRONT3D_INTRINSICS, lengths
from buol.models.lifting import Lifting

CONF = Path(__file__).resolve().parents[1] / "conf"
PAPER = OmegaConf.load(CONF / "lengths" / "paper.yaml")


def _compose(*overrides: str):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("train", overrides=["paths.output_dir=/tmp/buol-cfg", *overrides])


def test_rule_nearest_halves_up_never_below_one_unit():
    assert lengths.voxels(0.09, 0.03) == 3  # 2.9999999999999996 in floating point
    assert lengths.voxels(0.06, 0.12) == 1  # exactly half a voxel rounds up
    assert lengths.voxels(0.05, 0.12) == 1  # below half a voxel: still one voxel
    assert lengths.voxels(0.0, 0.12) == 1
    assert lengths.voxels(0.0, 0.12, minimum=0) == 0
    assert lengths.voxels(0.17, 0.12) == 1 and lengths.voxels(0.18, 0.12) == 2
    assert lengths.planes(0.30, 50, 6.0) == 3  # 2.5 planes of 12 cm
    assert lengths.kernel(0.12, 0.12) == 3 and lengths.kernel(0.01, 0.12) == 3
    # The truncation must exceed the grouping's 1.5-voxel surface threshold.
    assert lengths.truncation_voxels(0.09, 0.12) == 2
    assert lengths.truncation_voxels(0.09, 0.06) == 2  # 1.5 -> 2
    with pytest.raises(ValueError, match="unit > 0"):
        lengths.voxels(0.1, 0.0)
    with pytest.raises(ValueError, match="length >= 0"):
        lengths.voxels(-0.1, 0.03)


def test_paper_metres_give_the_official_counts_at_3cm_and_6cm_planes():
    s, m, depth = 0.03, 100, 6.0
    assert lengths.truncation_voxels(PAPER.truncation, s) == 3
    assert lengths.voxels(PAPER.surface_band, s) == 3
    assert lengths.kernel(PAPER.region_dilation, s) == 9  # ~ official 5^3 of all sites
    assert lengths.voxels(PAPER.fill_radius, s) == 3
    assert lengths.planes(PAPER.occupancy_dilation, m, depth) == 1  # 3x3x3 max-pool
    assert lengths.planes(PAPER.occupancy_mask_dilation, m, depth) == 2  # 5x5x5 max-pool
    assert lengths.planes(PAPER.lift_front, m, depth) == 3
    assert lengths.planes(PAPER.lift_back, m, depth) == 5


def test_composed_configs_convert_for_their_grid():
    paper = _compose("experiment=front3d_paper", "data.root=/nonexistent")
    default = _compose()
    counts = {}
    for name, cfg in (("paper", paper), ("default", default)):
        s3 = cfg.model.stage3d
        counts[name] = (
            cfg.data.truncation, s3.lifting.surface_band, s3.lifting.front_margin,
            s3.lifting.back_margin, s3.model.region_kernel, s3.loss.mask_kernel,
            s3.model.truncation, s3.loss.truncation, s3.grouping_options.fill_radius,
            cfg.data.targets.occupancy_dilation, cfg.data.targets.occupancy_mask_dilation,
        )
    assert counts["paper"] == (3, 3, 3, 5, 9, 9, 3, 3, 3, 1, 2)
    # 12 cm voxels and planes (module docstring's rule): 0.09 -> 1 (truncation: 2),
    # 0.18 -> 2 planes, 0.30 -> 3 planes, 0.12 -> 1 voxel (kernel 3), 0.06 -> 1 plane.
    assert counts["default"] == (2, 1, 2, 3, 3, 3, 2, 2, 1, 1, 1)
    # One override of a length in metres reaches every component that uses it.
    wide = _compose("lengths.region_dilation=0.18")
    assert wide.model.stage3d.model.region_kernel == wide.model.stage3d.loss.mask_kernel == 5


@pytest.mark.parametrize("voxel_size", [0.03, 0.06, 0.12])
def test_same_physical_rule_on_every_grid(voxel_size):
    """Where the lengths are whole multiples of the unit, every grid gives the same metres;
    elsewhere the result is within half a unit (or the one-unit minimum)."""
    for key in ("surface_band", "region_dilation", "fill_radius"):
        metres = lengths.voxels(PAPER[key], voxel_size) * voxel_size
        assert metres == pytest.approx(PAPER[key]) or (
            abs(metres - PAPER[key]) <= voxel_size / 2 + 1e-9 or metres == voxel_size
        )
    fine, coarse = (lengths.voxels(PAPER.region_dilation, s) * s for s in (0.03, 0.06))
    assert fine == pytest.approx(coarse) == pytest.approx(0.12)


def _lifted_depths(grid_size: int, voxel_size: float, num_planes: int, mode: str) -> torch.Tensor:
    """Camera z of the voxels lifted on the central pixel for a flat wall at 3 m."""
    lift_kw = dict(grid_size=grid_size, voxel_size=voxel_size, num_planes=num_planes)
    band = lengths.voxels(PAPER.surface_band, voxel_size)
    front = lengths.planes(PAPER.lift_front, num_planes, 6.0)
    back = lengths.planes(PAPER.lift_back, num_planes, 6.0)
    lifting = Lifting(mode=mode, surface_band=band, front_margin=front, back_margin=back,
                      far_bound="frustum", **lift_kw)
    camera = FRONT3D_INTRINSICS.rescale(16, 12)
    k = torch.tensor(camera.matrix(), dtype=torch.float32)
    depth = torch.full((1, 12, 16), 3.0)
    out = lifting(depth=depth, intrinsic=k, semantic2d=torch.zeros(1, 13, 12, 16),
                  occupancy2d=torch.zeros(1, num_planes, 12, 16))
    proj = lifting.grid(k, 16, 12).projection
    centre = proj.pixel == 6 * 16 + 8
    chosen = out["mask"].reshape(-1)[proj.voxel[centre]]
    return proj.depth[centre][chosen]


@pytest.mark.parametrize("grid_size, voxel_size, num_planes", [(64, 0.12, 50), (128, 0.06, 100)])
def test_grids_lift_the_converted_metric_band(grid_size, voxel_size, num_planes):
    """BU's band and BUOL's front margin, lifted on a 64^3 grid of 12 cm and a 128^3 grid of
    6 cm: the lifted depths follow the metres of conf/lengths rounded by the one rule (the
    256^3 grid's counts are the official ones, test above)."""
    band = lengths.voxels(PAPER.surface_band, voxel_size) * voxel_size
    assert abs(band - PAPER.surface_band) <= voxel_size / 2 + 1e-9 or band == voxel_size
    z = _lifted_depths(grid_size, voxel_size, num_planes, "surface")
    assert z.min() >= 3.0 - band - 1e-5 and z.max() <= 3.0 + band + 1e-5
    assert z.min() < 3.0 - band + voxel_size and z.max() > 3.0 + band - voxel_size
    step = 6.0 / num_planes
    front = lengths.planes(PAPER.lift_front, num_planes, 6.0)
    # p > plane(3 m) - front: lifted from the near boundary of plane(3 m) - front + 1.
    start = (int(3.0 / step + 1e-9) - front + 1) * step
    z = _lifted_depths(grid_size, voxel_size, num_planes, "occupancy")
    assert start - 1e-5 <= z.min() < start + voxel_size
    assert abs(3.0 - start - PAPER.lift_front + step) <= step / 2 + 1e-9


def test_anisotropic_dilation_matches_a_naive_loop():
    volume = torch.zeros(7, 9, 9, dtype=torch.bool)
    volume[3, 4, 4] = volume[0, 8, 1] = True
    got = dilate(volume, (3, 5, 5))
    want = torch.zeros_like(volume)
    for d, h, w in volume.nonzero().tolist():
        want[max(d - 1, 0) : d + 2, max(h - 2, 0) : h + 3, max(w - 2, 0) : w + 3] = True
    assert torch.equal(got, want)
    assert torch.equal(dilate(volume, 3), dilate(volume, (3, 3, 3)))
    with pytest.raises(ValueError, match="odd"):
        dilate(volume, (3, 4, 3))
