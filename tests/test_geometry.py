"""The voxel <-> camera <-> pixel convention of ``buol.geometry`` and the frustum mask."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from buol.geometry import FRONT3D_INTRINSICS, FrustumGrid, Intrinsics, paper_grid, scaled_grid

LIFT = FRONT3D_INTRINSICS.rescale(160, 120)
# Matterport sample camera at 320 x 240 (values from the reference-data README), off-centre.
MATTERPORT_K = Intrinsics(
    fx=269.42, fy=252.6984375, cx=159.21068022, cy=125.21473998, width=320, height=240
)


def test_front3d_intrinsics_rescaled_to_lifting_size():
    assert LIFT.fx == pytest.approx(138.564, abs=1e-3)
    assert LIFT.fy == pytest.approx(138.564, abs=1e-3)
    assert (LIFT.cx, LIFT.cy, LIFT.width, LIFT.height) == (79.5, 59.5, 160, 120)


def test_matterport_intrinsics_rescaled_to_lifting_size():
    k = MATTERPORT_K.rescale(160, 120)
    assert (k.fx, k.fy) == pytest.approx((134.71, 126.349), abs=1e-3)
    assert (k.cx, k.cy) == pytest.approx((79.356, 62.345), abs=1e-3)


def test_paper_grid_constants():
    grid = paper_grid(LIFT)
    assert grid.box_size.tolist() == [231, 174, 187]
    np.testing.assert_allclose(grid.box_min, [-114.748, -85.881, 13.333], atol=1e-3)
    np.testing.assert_allclose(grid.centre, [127.75, 128.12, 22.17], atol=5e-3)


@pytest.mark.parametrize("grid_size", [64, 256])
def test_voxel_camera_round_trip(grid_size):
    grid = scaled_grid(LIFT, grid_size)
    ijk = torch.rand(1000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    ijk = ijk * (grid_size - 1)
    back = grid.camera_to_voxel(grid.voxel_to_camera(ijk))
    torch.testing.assert_close(back, ijk, atol=1e-9, rtol=0)
    # The axis directions of the convention: +i is -X, +j is -Y, +k is +Z.
    step = grid.voxel_to_camera(torch.eye(3, dtype=torch.float64)) - grid.voxel_to_camera(
        torch.zeros(3, 3, dtype=torch.float64)
    )
    expected = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)) * grid.voxel_size
    torch.testing.assert_close(step, expected)


def test_camera_pixel_round_trip_at_depth():
    grid = paper_grid(MATTERPORT_K.rescale(160, 120))
    gen = torch.Generator().manual_seed(1)
    uv = torch.rand(500, 2, dtype=torch.float64, generator=gen) * torch.tensor([160.0, 120.0])
    depth = 0.4 + 5.6 * torch.rand(500, dtype=torch.float64, generator=gen)
    xyz = grid.pixel_to_camera(uv, depth)
    uv_back, z = grid.camera_to_pixel(xyz)
    torch.testing.assert_close(uv_back, uv, atol=1e-9, rtol=0)
    torch.testing.assert_close(z, depth, atol=1e-12, rtol=0)
    # The principal point is the optical axis.
    k = grid.intrinsics
    centre = grid.pixel_to_camera(torch.tensor([k.cx, k.cy]), torch.tensor(2.0))
    torch.testing.assert_close(centre, torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64))


def _naive_projection(grid: FrustumGrid) -> dict[int, tuple[int, float, int, float, float]]:
    """Per-voxel loop of the validity rule: voxel -> (pixel, depth, plane, u, v)."""
    k, c, s, g = grid.intrinsics, grid.centre, grid.voxel_size, grid.grid_size
    out = {}
    for i in range(g):
        for j in range(g):
            for kk in range(g):
                x, y, z = (c[0] - i) * s, (c[1] - j) * s, (kk - c[2]) * s
                if not grid.depth_min <= z <= grid.depth_max:
                    continue
                u, v = k.fx * x / z + k.cx, k.fy * y / z + k.cy
                if 0 <= u < k.width and 0 <= v < k.height:
                    plane = min(max(math.floor(z * grid.num_planes / grid.plane_depth), 0), 99)
                    pixel = math.floor(v) * k.width + math.floor(u)
                    out[(i * g + j) * g + kk] = (pixel, z, plane, u, v)
    return out


@pytest.mark.parametrize(
    "intrinsics", [LIFT, MATTERPORT_K.rescale(160, 120)], ids=["3dfront", "mp"]
)
def test_vectorised_projection_matches_naive_loop(intrinsics):
    grid = scaled_grid(intrinsics, 20)  # 38.4 cm voxels over the same frustum
    naive = _naive_projection(grid)
    proj = grid.projection
    assert len(naive) > 100  # the small grid still sees a real frustum
    assert sorted(naive) == sorted(proj.voxel.tolist())
    order = torch.argsort(proj.voxel)
    expect = torch.tensor([naive[v] for v in sorted(naive)], dtype=torch.float64)
    assert proj.pixel[order].tolist() == expect[:, 0].long().tolist()
    assert proj.plane[order].tolist() == expect[:, 2].long().tolist()
    torch.testing.assert_close(proj.depth[order].double(), expect[:, 1], atol=1e-6, rtol=0)
    torch.testing.assert_close(proj.u[order].double(), expect[:, 3], atol=1e-4, rtol=0)
    torch.testing.assert_close(proj.v[order].double(), expect[:, 4], atol=1e-4, rtol=0)
    mask = grid.frustum_mask().view(-1)
    assert mask.sum().item() == len(naive) and mask[proj.voxel].all()


def test_plane_index():
    grid = paper_grid(LIFT)  # 100 planes over [0, 6) m, 6 cm each
    depth = torch.tensor([-1.0, 0.0, 0.0599, 0.06, 0.4, 3.0, 5.99, 6.0, 9.0], dtype=torch.float64)
    expected = [min(max(math.floor(d * 100 / 6.0), 0), 99) for d in depth.tolist()]
    assert grid.plane_index(depth).tolist() == expected == [0, 0, 0, 1, 6, 50, 99, 99, 99]
    planes = torch.arange(100)
    assert torch.equal(grid.plane_index(grid.plane_depth_of(planes) + 1e-6), planes)


def _frustum_volume(k: Intrinsics, near: float, far: float) -> float:
    """Analytic volume (m^3) of the pyramid frustum of a W x H image between two depths."""
    return (k.width / k.fx) * (k.height / k.fy) * (far**3 - near**3) / 3.0


def _lattice(grid: FrustumGrid) -> tuple[np.ndarray, float]:
    """Where the masked voxel centres sit: ((3,) offset of the lowest centre from the frustum
    box's corner in voxels (0.5: the cells start on the corner), the masked volume / the analytic
    volume of the pyramid between the outermost planes' cell faces (z_min - s/2, z_max + s/2))."""
    s = grid.voxel_size
    xyz = grid.voxel_to_camera(grid.voxel_coordinates(grid.projection.voxel)).numpy()
    lo = xyz.min(0)
    k = grid.intrinsics
    corner = np.array([-k.cx * grid.depth_max / k.fx, -k.cy * grid.depth_max / k.fy,
                       grid.depth_min])  # fmt: skip
    volume = grid.frustum_mask().sum().item() * s**3
    cells = _frustum_volume(k, lo[2] - s / 2, xyz[:, 2].max() + s / 2)
    return (lo - corner) / s, volume / cells


# Offsets of the lowest centre from the box corner (x, y, z), voxels: the un-floored padding
# (G - box) / 2 of the official centre formula puts the cells on the corner (0.5) where it is
# a half-integer (x at 256^3: 12.5; z: 8.5 and 34.5) and half a voxel off it (1.0) elsewhere.
LATTICE = {64: (1.0, 1.0, 0.5), 256: (0.5, 1.0, 0.5)}


@pytest.mark.parametrize("grid_size", [64, 256])
def test_grid_covers_the_same_frustum(grid_size):
    """The 64^3 grid of 12 cm voxels and the 256^3 grid of 3 cm voxels hold the same metric
    frustum: the masked voxels' volume is the pyramid between the outermost planes' cell faces
    within 0.1 % (measured 0.04 % at 64^3, 0.003 % at 256^3) and the analytic frustum
    (71.98 m^3) within 2.1 % / 0.6 % (measured 73.46 / 72.34 m^3: at 64^3 the last plane's cells
    end at 6.04 m); the centres sit on the lattice of the official centre formula, to 1e-9
    voxel. A grid shifted by half a voxel fails both."""
    grid, paper = scaled_grid(LIFT, grid_size), paper_grid(LIFT)
    np.testing.assert_allclose(grid.box_min * grid.voxel_size, paper.box_min * paper.voxel_size)
    offsets, ratio = _lattice(grid)
    np.testing.assert_allclose(offsets, LATTICE[grid_size], atol=1e-9)
    assert ratio == pytest.approx(1.0, abs=1e-3)
    volume = grid.frustum_mask().sum().item() * grid.voxel_size**3
    analytic = _frustum_volume(LIFT, 0.4, 6.0)
    assert 1.0 < volume / analytic < {64: 1.021, 256: 1.006}[grid_size]
    xyz = grid.voxel_to_camera(grid.voxel_coordinates(grid.projection.voxel))
    assert xyz[:, 2].min() >= 0.4 and xyz[:, 2].max() <= 6.0
    # Control: the same grid with every centre half a voxel further along each axis.
    shifted = scaled_grid(LIFT, grid_size)
    shifted.__dict__["centre"] = grid.centre + 0.5  # the cached_property, overridden
    offsets, ratio = _lattice(shifted)
    assert np.abs(offsets - LATTICE[grid_size]).min() > 0.49
    assert not 1.0 < shifted.frustum_mask().sum().item() * grid.voxel_size**3 / analytic < 1.021


def _one_voxel_band(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(inner, outer) boundary bands of a (G, G, G) mask, 26-neighbourhood."""
    m = mask[None, None].float()
    dilated = F.max_pool3d(m, 3, stride=1, padding=1)[0, 0].bool()
    eroded = ~F.max_pool3d((~mask)[None, None].float(), 3, stride=1, padding=1)[0, 0].bool()
    return mask & ~eroded, dilated & ~mask


def test_generated_mask_vs_shipped_frustum_mask(reference_data):
    """At paper scale our projection rule selects 2,679,316 voxels; the shipped
    ``frustum_mask.npz`` (2,659,390) differs on 92,084 voxels, every one of them within the
    shipped mask's one-voxel (26-neighbourhood) boundary band: ours-only voxels touch the mask
    from outside, shipped-only voxels lie on its inner boundary."""
    with np.load(reference_data / "frustum_mask.npz") as archive:
        shipped = torch.from_numpy(archive["mask"])
    ours = paper_grid(LIFT).frustum_mask()
    assert int(shipped.sum()) == 2_659_390
    assert int(ours.sum()) == 2_679_316
    diff = ours != shipped
    assert int(diff.sum()) == 92_084
    inner, outer = _one_voxel_band(shipped)
    assert not (ours & ~shipped & ~outer).any()
    assert not (shipped & ~ours & ~inner).any()
