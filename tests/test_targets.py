"""Training targets against hand-made scenes and naive per-voxel / per-pixel loops."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from buol.data.readers import RawFrame
from buol.data.targets import build_sample
from buol.data.targets2d import (
    filter_instances,
    gaussian_heatmap,
    multiplane_occupancy,
    renumber,
    resize_nearest,
)
from buol.data.targets3d import instance_band
from buol.geometry import FRONT3D_INTRINSICS, scaled_grid

W, H, G, M = 64, 48, 32, 12  # image, grid, planes of the hand-made scenes
BOX_ID, WALL_ID, FLOOR_ID = 7, 50, 60


def make_grid(num_planes: int = M):
    return scaled_grid(FRONT3D_INTRINSICS.rescale(W // 2, H // 2), G, num_planes=num_planes)


def box_scene() -> RawFrame:
    """A chair-class box (raw id 7) in front of a wall plane; floor strip at the image bottom."""
    grid = make_grid()
    surface = np.zeros((G, G, G), dtype=bool)
    semantic3d = np.zeros((G, G, G), dtype=np.int64)
    instance3d = np.zeros((G, G, G), dtype=np.int64)
    wall_k = int(round(grid.camera_to_voxel(torch.tensor([0.0, 0.0, 4.0]))[2].item()))
    inside = grid.frustum_mask().numpy()
    semantic3d[:, :, wall_k][inside[:, :, wall_k]] = 10
    box = np.zeros_like(surface)
    c = grid.camera_to_voxel(torch.tensor([0.0, 0.0, 2.0])).round().long().tolist()
    box[c[0] - 2 : c[0] + 2, c[1] - 2 : c[1] + 2, c[2] - 2 : c[2] + 2] = True
    shell = box & ~ndimage.binary_erosion(box)
    semantic3d[shell], instance3d[shell] = 3, BOX_ID
    surface = semantic3d > 0
    geometry = ndimage.distance_transform_edt(~surface).astype(np.float32)

    semantic2d = np.full((H, W), 10, dtype=np.int64)
    instance2d = np.full((H, W), WALL_ID, dtype=np.int64)
    semantic2d[40:], instance2d[40:] = 11, FLOOR_ID
    semantic2d[18:26, 24:36], instance2d[18:26, 24:36] = 3, BOX_ID
    depth = np.where(instance2d == BOX_ID, 2.0, 4.0).astype(np.float32)
    return RawFrame(
        rgb=np.zeros((H, W, 3), dtype=np.uint8), depth=depth, semantic2d=semantic2d,
        instance2d=instance2d, geometry=geometry, semantic3d=semantic3d, instance3d=instance3d,
        weighting=np.ones((G, G, G), dtype=np.float32),
        intrinsics=FRONT3D_INTRINSICS.rescale(W, H), frustum_mask=None, frame="scene/0001",
    )


# ------------------------------------------------------------------ instance filter
def squares(ids_classes_sizes, shape=(240, 320)):
    """Instance map with one square block per (id, class, side) on a wall background id 1."""
    semantic = np.full(shape, 10, dtype=np.int64)
    instance = np.ones(shape, dtype=np.int64)
    x = 0
    for ident, cls, side in ids_classes_sizes:
        semantic[:side, x : x + side], instance[:side, x : x + side] = cls, ident
        x += side
    return semantic, instance


def test_dahnert_size_limit_is_strict_and_scales_with_area():
    # 14x14 = 196 and 8x25 = 200 <= 200 dropped; 8x26 = 208 > 200 kept; majority-wall 9 dropped.
    sem, inst = squares([(4, 3, 14), (6, 5, 15)])
    sem[0:20, 100:120], inst[0:20, 100:120] = 10, 9
    sem[50:58, 0:25], inst[50:58, 0:25] = 2, 11
    sem[60:68, 0:26], inst[60:68, 0:26] = 2, 12
    kept = filter_instances(sem, inst, rule="dahnert")
    assert kept.ids.tolist() == [6, 12] and kept.classes2d.tolist() == [5, 2]
    # At 160 x 120 the limit is 50 px: 7x7 = 49 dropped, 8x8 = 64 kept.
    sem, inst = squares([(4, 3, 7), (6, 5, 8)], shape=(120, 160))
    assert filter_instances(sem, inst, rule="dahnert").ids.tolist() == [6]


def test_dahnert_keeps_the_first_15_ascending_ids():
    specs = [(ident, 1 + ident % 9, 15) for ident in range(40, 20, -1)]  # 20 ids, descending in x
    sem, inst = squares(specs)
    kept = filter_instances(sem, inst, rule="dahnert")
    assert kept.ids.tolist() == list(range(21, 36))
    assert kept.classes2d.tolist() == [1 + i % 9 for i in range(21, 36)]
    assert filter_instances(sem, inst, rule="buol").ids.tolist() == list(range(21, 41))


def test_buol_uses_the_first_pixel_and_dahnert_the_majority():
    sem, inst = squares([(5, 4, 20), (8, 2, 3)])
    sem[0, 0] = 10  # id 5: first pixel wall, majority sofa
    assert filter_instances(sem, inst, rule="buol").ids.tolist() == [8]  # 9 px, no size limit
    assert filter_instances(sem, inst, rule="dahnert").ids.tolist() == [5]


def test_renumber_ascending_raw_ids_and_zeroes_the_rest():
    raw = torch.tensor([[0, 30, 12], [99, 12, 7]])
    out = renumber(np.array([7, 12, 30]), raw)
    assert out.tolist() == [[0, 3, 2], [0, 2, 1]]


# ------------------------------------------------------------------ 2D
def test_gaussian_heatmap_matches_naive_loop():
    centers = torch.tensor([[3.2, 4.6], [10.0, 0.4], [-30.0, 2.0]])
    sigma = 1.5
    heat = gaussian_heatmap((12, 9), centers, sigma)
    radius = math.ceil(3 * sigma + 1)
    naive = np.zeros((12, 9))
    for y, x in itertools.product(range(12), range(9)):
        for cy, cx in torch.round(centers).tolist():
            if abs(y - cy) <= radius and abs(x - cx) <= radius:
                g = math.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * sigma**2))
                naive[y, x] = max(naive[y, x], g)
    np.testing.assert_allclose(heat.numpy(), naive, rtol=1e-5, atol=1e-7)


def test_resize_nearest_subsamples_even_pixels():
    image = torch.arange(48).view(6, 8)
    assert resize_nearest(image, 3, 4).tolist() == image[::2, ::2].tolist()


def test_box_in_front_of_wall_2d_targets():
    sample = build_sample(box_scene(), make_grid())
    h, w = H // 2, W // 2
    box = np.zeros((h, w), dtype=bool)
    box[9:13, 12:18] = True
    assert (sample["instance2d"].numpy() == box).all()  # kept ids renumbered: box -> 1
    center = np.array([10.5, 14.5])
    rows, cols = np.mgrid[:h, :w]
    offset = sample["offset2d"].numpy()
    np.testing.assert_allclose(offset[0][box], (center[0] - rows)[box])
    np.testing.assert_allclose(offset[1][box], (center[1] - cols)[box])
    assert (offset[:, ~box] == 0).all() and (sample["offset_weight2d"].numpy() == box).all()
    heat = sample["center2d"][0].numpy()
    sigma = 8 * math.sqrt(h * w / (320 * 240))
    peak = np.unravel_index(heat.argmax(), heat.shape)
    assert heat.max() == 1.0 and peak in {(10, 14), (10, 15), (11, 14), (11, 15)}
    assert heat[peak[0], peak[1] + 3] == pytest.approx(math.exp(-9 / (2 * sigma**2)), rel=1e-5)
    # 24 px < 4096 * (32 * 24) / (320 * 240) = 40.96: small-instance CE weight 3 on the box.
    weight = sample["semantic_weight2d"].numpy()
    assert (weight[box] == 3).all() and (weight[~box] == 1).all()
    assert (sample["center_weight2d"] == 1).all()
    assert sample["semantic2d"][10, 14] == 3 and sample["semantic2d"][22, 0] == 11
    assert sample["instance_class"].tolist() == [0, 3] + [0] * 30


def naive_projection(grid):
    """Per voxel: (valid, pixel row, pixel col, plane) with plain float arithmetic."""
    k, c, s = grid.intrinsics, grid.centre, grid.voxel_size
    out = {}
    for i, j, kk in itertools.product(range(grid.grid_size), repeat=3):
        x, y, z = (c[0] - i) * s, (c[1] - j) * s, (kk - c[2]) * s
        if not grid.depth_min <= z <= grid.depth_max:
            continue
        u, v = k.fx * x / z + k.cx, k.fy * y / z + k.cy
        if 0 <= u < k.width and 0 <= v < k.height:
            plane = min(int(z * grid.num_planes // grid.plane_depth), grid.num_planes - 1)
            out[(i, j, kk)] = (int(math.floor(v)), int(math.floor(u)), plane)
    return out


def naive_dilate(cells: np.ndarray, size: int) -> np.ndarray:
    out = np.zeros_like(cells)
    r = size // 2
    for idx in zip(*np.nonzero(cells)):
        lo = [max(a - r, 0) for a in idx]
        out[lo[0] : idx[0] + r + 1, lo[1] : idx[1] + r + 1, lo[2] : idx[2] + r + 1] = 1
    return out


def test_multiplane_occupancy_matches_naive_loop():
    grid = make_grid()
    rng = np.random.default_rng(0)
    occupied = torch.from_numpy(rng.random((G, G, G)) < 0.02)
    frustum = torch.from_numpy(rng.random((G, G, G)) < 0.8)
    depth = torch.from_numpy(rng.uniform(0.5, 3.0, (H // 2, W // 2)).astype(np.float32))
    depth[0, :5] = 0.0
    target, mask = multiplane_occupancy(occupied, frustum, depth, grid, margin=0.6)

    cells = np.zeros((M, H // 2, W // 2))
    for (i, j, k), (v, u, plane) in naive_projection(grid).items():
        if occupied[i, j, k] and frustum[i, j, k]:
            cells[plane, v, u] = 1
    np.testing.assert_array_equal(target.numpy(), naive_dilate(cells, 3))
    loss = np.zeros_like(cells)
    top = max(int(d * M // grid.plane_depth) for d in depth[depth > 0].tolist()) + 1  # 0.6 m
    for p, v, u in itertools.product(range(M), range(H // 2), range(W // 2)):
        d = float(depth[v, u])
        loss[p, v, u] = d > 0 and int(d * M // grid.plane_depth) < p < top
    np.testing.assert_array_equal(mask.numpy(), naive_dilate(loss, 5))
    assert 0 < target.mean() < 1 and 0 < mask.mean() < 1


# ------------------------------------------------------------------ 3D
def naive_band(instance, labelled, occupied, radius):
    src = np.argwhere(labelled)
    out = np.where(occupied & labelled, instance, 0)
    for p in np.argwhere(occupied & ~labelled):
        dist = np.sqrt(((src - p) ** 2).sum(1))
        best = dist.argmin()
        if dist[best] <= radius:
            out[tuple(p)] = instance[tuple(src[best])]
    return out


def test_instance_band_takes_the_nearest_label():
    frame = box_scene()
    occupied = frame.geometry < 3
    labelled = frame.semantic3d > 0
    instance = np.where(frame.instance3d == BOX_ID, 1, 0)
    band = instance_band(
        torch.from_numpy(instance), torch.from_numpy(labelled), torch.from_numpy(occupied), radius=4
    ).numpy()
    naive = naive_band(instance, labelled, occupied, 4)
    # Equidistant voxels may pick either label: compare where the nearest label is unique.
    dist_box = ndimage.distance_transform_edt(instance == 0)
    dist_other = ndimage.distance_transform_edt(~(labelled & (instance == 0)))
    unique = occupied & (dist_box != dist_other)
    np.testing.assert_array_equal(band[unique], naive[unique])
    assert (band[occupied & (dist_box < dist_other)] == 1).all()
    assert (band[occupied & (dist_box > dist_other)] == 0).all()
    assert (band == 1).sum() > (instance == 1).sum()  # grew off the surface


def test_offset3d_matches_naive_loop_and_2d_offsets():
    frame, grid = box_scene(), make_grid()
    sample = build_sample(frame, grid)
    occupied = frame.geometry < grid.truncation
    instance = np.where(frame.instance3d == BOX_ID, 1, 0)
    members = naive_band(instance, frame.semantic3d > 0, occupied, grid.truncation + 1) == 1
    proj = naive_projection(grid)
    centre2d = (10.5, 14.5)
    mean = np.argwhere(members).mean(axis=0)
    offset = np.zeros((3, G, G, G))
    offset_voxel = np.zeros((3, G, G, G))
    for i, j, k in np.argwhere(members):
        if (i, j, k) in proj:
            v, u, _ = proj[(i, j, k)]
            offset[:, i, j, k] = (centre2d[0] - v, centre2d[1] - u, mean[2] - k)
            offset_voxel[:, i, j, k] = mean - (i, j, k)
    weight = sample["offset3d_weight"].numpy() > 0
    assert weight.sum() > 0 and weight.sum() == (np.abs(offset).sum(0) > 0).sum()
    np.testing.assert_allclose(sample["offset3d"].numpy(), offset, atol=1e-4)
    np.testing.assert_allclose(sample["offset3d_voxel"].numpy(), offset_voxel, atol=1e-4)
    # A voxel seen at a box pixel points where the 2D offset of that pixel points.
    for i, j, k in np.argwhere(weight)[:50]:
        v, u, _ = proj[(i, j, k)]
        if sample["instance2d"][v, u] == 1:
            assert sample["offset3d"][:2, i, j, k].tolist() == sample["offset2d"][:, v, u].tolist()
    heat = sample["center3d"].numpy()
    assert heat.max() == 1.0 and tuple(np.argwhere(heat == 1)[0]) == tuple(np.round(mean))


def test_3d_targets_of_the_box_scene():
    frame, grid = box_scene(), make_grid()
    wall = np.argwhere(frame.semantic3d == 10)[:40].T
    frame.instance3d[tuple(wall)] = BOX_ID  # stuff voxels carrying the box id (as in Matterport)
    s = build_sample(frame, grid)
    box = (frame.instance3d == BOX_ID) & (frame.semantic3d == 3)
    assert torch.equal(s["instance3d"], torch.from_numpy(box).long())
    assert s["instance_class"][1] == 3  # majority ignores wall votes
    assert torch.equal(s["semantic3d"], torch.from_numpy(frame.semantic3d))
    assert s["geometry"].max() == grid.truncation and s["geometry"].dtype == torch.float32
    assert torch.equal(s["occupancy3d"], torch.from_numpy(frame.geometry < 3))
    assert torch.equal(s["frustum_mask"], grid.frustum_mask())
    # The box (2 m) sits on plane floor(2 * 12 / 6) = 4 of its pixels; the loss mask starts
    # behind it (plane 5, dilated by 2) and ends at the wall plane 8 + 0.6 m = 1 plane (+ 2).
    assert s["occupancy2d"][4, 10, 14] == 1 and s["occupancy2d"][0, 10, 14] == 0
    weight = s["occupancy2d_weight"][:, 10, 14].tolist()
    assert weight == [0, 0, 0] + [1] * 8 + [0]


def test_dataset_mask_restricts_frustum_and_occupancy():
    frame, grid = box_scene(), make_grid()
    mask = np.zeros((G, G, G), dtype=bool)
    s = build_sample(frame, grid, dataset_mask=mask)
    assert not s["frustum_mask"].any() and not s["occupancy2d"].any()


def test_bad_input_names_the_key_and_frame():
    frame, grid = box_scene(), make_grid()
    frame.weighting = np.ones((G, G, G - 1), dtype=np.float32)
    with pytest.raises(ValueError, match=r"scene/0001: weighting has shape"):
        build_sample(frame, grid)
    with pytest.raises(ValueError, match="grid intrinsics"):
        build_sample(box_scene(), scaled_grid(FRONT3D_INTRINSICS.rescale(W, H), G))
    with pytest.raises(ValueError, match="instance_slots=2"):
        frame = box_scene()
        frame.semantic2d[:4, :4], frame.instance2d[:4, :4] = 1, 3
        build_sample(frame, grid, instance_slots=2)
    with pytest.raises(TypeError, match="unexpected keyword"):
        build_sample(box_scene(), grid, sigma=3)


# ------------------------------------------------------------------ real 3D-Front frame
def test_reference_front3d_frame(reference_data, tmp_path):
    from buol.data.readers import read_frame
    from buol.geometry import paper_grid

    (tmp_path / "scene").symlink_to(reference_data / "front3d-sample")
    frame = read_frame(tmp_path, "scene/0007", "front3d")
    kept = filter_instances(frame.semantic2d, frame.instance2d, rule="dahnert")
    assert kept.ids.tolist() == [18, 23, 24]  # table 26 has 136 px <= 200
    grid = paper_grid(frame.intrinsics.rescale(160, 120))
    mask = np.load(reference_data / "frustum_mask.npz")["mask"]
    s = build_sample(frame, grid, dataset_mask=mask, instance_rule="buol")
    assert s["instance_class"][:6].tolist() == [0, 9, 4, 5, 5, 0]  # 18, 23, 24, 26 ascending
    for new, raw in enumerate([18, 23, 24, 26], start=1):
        assert torch.equal(s["instance3d"] == new, torch.from_numpy(frame.instance3d == raw))
    # Surface voxels land on the GT depth: the depth plane of most valid pixels is occupied.
    depth = s["depth"]
    plane = grid.plane_index(depth)
    rows, cols = torch.nonzero(depth > 0, as_tuple=True)
    assert s["occupancy2d"][plane[rows, cols], rows, cols].float().mean() > 0.95
    # 3D offsets of voxels seen at a pixel of their own instance equal that pixel's 2D offset.
    proj = grid.projection
    inst = s["instance3d"].view(-1)[proj.voxel]
    seen = (inst > 0) & (s["instance2d"].view(-1)[proj.pixel] == inst)
    assert seen.sum() > 1000
    off3 = s["offset3d"].view(3, -1)[:2, proj.voxel[seen]]
    off2 = s["offset2d"].view(2, -1)[:, proj.pixel[seen]]
    torch.testing.assert_close(off3, off2)
