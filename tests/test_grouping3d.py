"""3D grouping: hand-made scenes and naive loops on small grids."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from buol.geometry import FRONT3D_INTRINSICS, FrustumGrid
from buol.models.grouping3d import (
    extract_surface,
    find_centers_3d,
    group_by_2d_centers,
    group_by_3d_centers,
    group_by_channels,
    scaled_min_segment_voxels,
)
from buol.models.grouping3d_merge import (
    fill_holes,
    fill_order,
    merge_panoptic,
    panoptic_from_outputs,
)

G = 24
GRID = FrustumGrid(FRONT3D_INTRINSICS.rescale(16, 12), grid_size=G, voxel_size=0.32, num_planes=20)
CHAIR, TABLE, SOFA, WALL = 3, 5, 4, 10


def _pixel(i: int, j: int, k: int) -> tuple[int, int]:
    """Pixel (u, v) of a voxel (floored projection), from the frustum formulas written out."""
    c, s, intr = GRID.centre, GRID.voxel_size, GRID.intrinsics
    x, y, z = (c[0] - i) * s, (c[1] - j) * s, (k - c[2]) * s
    return math.floor(intr.fx * x / z + intr.cx), math.floor(intr.fy * y / z + intr.cy)


def test_extract_surface_against_loop():
    gen = torch.Generator().manual_seed(0)
    occupancy = torch.randn(1, 6, 6, 6, generator=gen)
    geometry = torch.rand(1, 6, 6, 6, generator=gen) * 3
    logits = torch.randn(13, 6, 6, 6, generator=gen)
    semantic, surface, gated = extract_surface(occupancy, geometry, logits)
    for i, j, k in itertools.product(range(6), repeat=3):
        g = geometry[0, i, j, k].item() if occupancy[0, i, j, k] > 0 else 3.0
        assert gated[i, j, k].item() == pytest.approx(g)
        assert surface[i, j, k].item() == (abs(g) < 1.5)
        want = int(logits[:, i, j, k].argmax()) if abs(g) < 1.5 else 0
        assert semantic[i, j, k].item() == want
    assert 0 < surface.sum() < surface.numel()
    with pytest.raises(ValueError, match="semantic logits"):
        extract_surface(occupancy, geometry, logits[:, :5])


def _two_chairs():
    """Two chair blobs side by side at mid depth, offsets pointing to two 2D centers."""
    semantic = torch.zeros(G, G, G, dtype=torch.int64)
    semantic[8:11, 11:14, 12:15] = CHAIR  # towards the image's right (axis 0 runs along -X)
    semantic[13:16, 11:14, 12:15] = CHAIR
    centers = torch.tensor([[5.0, 10.0], [5.0, 5.0], [5.3, 9.8]])  # (y, x)
    classes = torch.tensor([CHAIR, CHAIR, TABLE])
    offset = torch.zeros(3, G, G, G)
    for i, j, k in semantic.nonzero().tolist():
        target = centers[0] if i < 12 else centers[1]
        u, v = _pixel(i, j, k)
        offset[0, i, j, k], offset[1, i, j, k] = target[0] - v + 0.3, target[1] - u - 0.2
    return semantic, offset, centers, classes


def test_two_chairs_become_two_instances_of_their_own_centers():
    semantic, offset, centers, classes = _two_chairs()
    out_semantic, instance = group_by_2d_centers(semantic, offset, centers, classes, grid=GRID)
    torch.testing.assert_close(out_semantic, semantic)
    # The table center sits exactly where the first chair's offsets point, but is no chair.
    assert set(instance[8:11, 11:14, 12:15].unique().tolist()) == {1}
    assert set(instance[13:16, 11:14, 12:15].unique().tolist()) == {2}
    assert (instance[semantic == 0] == 0).all()


def test_2d_center_grouping_against_loop():
    gen = torch.Generator().manual_seed(4)
    semantic = torch.randint(0, 13, (G, G, G), generator=gen) * (torch.rand(G, G, G) < 0.05)
    offset = torch.randn(3, G, G, G, generator=gen) * 3
    centers = torch.rand(7, 2, generator=gen) * torch.tensor([12.0, 16.0])
    classes = torch.tensor([1, 3, 3, 5, 5, 5, 9])
    out_semantic, instance = group_by_2d_centers(semantic, offset, centers, classes, grid=GRID)
    checked = 0
    for i, j, k in (semantic > 0).nonzero().tolist():
        label = int(semantic[i, j, k])
        own = [n for n in range(7) if classes[n] == label]
        if label > 9 or not own:  # stuff, or a thing category without a center (dropped)
            assert instance[i, j, k] == 0
            assert out_semantic[i, j, k] == (label if label > 9 else 0)
            continue
        u, v = _pixel(i, j, k)
        y, x = v + float(offset[0, i, j, k]), u + float(offset[1, i, j, k])
        nearest = min(own, key=lambda n: math.hypot(centers[n, 0] - y, centers[n, 1] - x))
        assert instance[i, j, k] == nearest + 1
        checked += 1
    assert checked > 50


def test_category_without_center_drop_or_single_instance():
    semantic, offset, centers, classes = _two_chairs()
    semantic[3:6, 11:14, 12:15] = SOFA  # no sofa center
    dropped, instance = group_by_2d_centers(semantic, offset, centers, classes, grid=GRID)
    assert (dropped[3:6, 11:14, 12:15] == 0).all() and (instance[3:6, 11:14, 12:15] == 0).all()
    kept, instance = group_by_2d_centers(
        semantic, offset, centers, classes, grid=GRID, fallback="single_instance"
    )
    sofa_ids = instance[3:6, 11:14, 12:15].unique()
    assert (kept[3:6, 11:14, 12:15] == SOFA).all() and len(sofa_ids) == 1 and sofa_ids[0] > 3
    with pytest.raises(ValueError, match="fallback"):
        group_by_2d_centers(semantic, offset, centers, classes, grid=GRID, fallback="nearest")


def _naive_peaks(heat: np.ndarray, threshold: float, kernel: int) -> set[tuple[int, int, int]]:
    r, peaks = kernel // 2, set()
    for i, j, k in itertools.product(*(range(n) for n in heat.shape)):
        window = heat[
            max(i - r, 0) : i + r + 1, max(j - r, 0) : j + r + 1, max(k - r, 0) : k + r + 1
        ]
        if heat[i, j, k] > threshold and heat[i, j, k] == window.max():
            peaks.add((i, j, k))
    return peaks


def test_find_centers_3d_against_loop():
    heat = torch.rand(9, 10, 11, generator=torch.Generator().manual_seed(1))
    centers = find_centers_3d(heat, threshold=0.3, nms_kernel=3, top_k=200)
    want = _naive_peaks(heat.numpy(), 0.3, 3)
    assert {tuple(c) for c in centers.tolist()} == want and len(want) > 5
    top = find_centers_3d(heat, threshold=0.3, nms_kernel=3, top_k=4)
    scores = sorted((float(heat[p]) for p in want), reverse=True)[:4]
    assert [float(heat[tuple(c)]) for c in top.tolist()] == scores


def test_group_by_3d_centers_with_majority_class():
    semantic = torch.zeros(G, G, G, dtype=torch.int64)
    semantic[2:6, 2:6, 2:6] = CHAIR
    semantic[2, 2, 2] = TABLE  # outvoted by the chair voxels of its instance
    semantic[14:18, 14:18, 14:18] = TABLE
    semantic[20:23, 2:5, 2:5] = WALL
    center3d = torch.zeros(G, G, G)
    grid = torch.stack(torch.meshgrid(*(torch.arange(G),) * 3, indexing="ij")).float()
    offset = torch.zeros(3, G, G, G)
    for center, region in (((4, 4, 4), np.s_[:, 0:10]), ((16, 16, 16), np.s_[:, 10:])):
        c = torch.tensor(center, dtype=torch.float32)
        center3d += torch.exp(-((grid - c[:, None, None, None]) ** 2).sum(0) / 8)
        offset[region] = (c[:, None, None, None] - grid)[region] + 0.4
    out_semantic, instance = group_by_3d_centers(semantic, center3d, offset)
    assert set(instance[2:6, 2:6, 2:6].unique().tolist()) == {1}
    assert set(instance[14:18, 14:18, 14:18].unique().tolist()) == {2}
    assert (out_semantic[2:6, 2:6, 2:6] == CHAIR).all() and (instance[semantic == WALL] == 0).all()
    no_centers, none_instance = group_by_3d_centers(semantic, center3d * 0, offset)
    assert (no_centers[semantic == CHAIR] == 0).all() and (none_instance == 0).all()
    assert (no_centers[semantic == WALL] == WALL).all()


def test_group_by_channels():
    semantic = torch.zeros(4, 4, 4, dtype=torch.int64)
    semantic[0] = CHAIR
    semantic[0, 0, 0] = TABLE
    semantic[3] = WALL
    logits = torch.zeros(5, 4, 4, 4)
    logits[0] = 10.0  # "no instance" is the argmax but never chosen on thing voxels
    logits[2, 0] = 1.0
    logits[4, 0, 3] = 2.0
    out_semantic, instance = group_by_channels(semantic, logits)
    assert (instance[0, :3] == 2).all() and (instance[0, 3] == 4).all()
    assert out_semantic[0, 0, 0] == CHAIR and (instance[1:] == 0).all()
    assert (out_semantic[3] == WALL).all()


def test_merge_min_segment_size_and_consecutive_ids():
    semantic = torch.zeros(8, 8, 8, dtype=torch.int64)
    instance = torch.zeros_like(semantic)
    semantic[0, :3, :4], instance[0, :3, :4] = CHAIR, 40  # 12 voxels: kept
    semantic[1, :2, :2], instance[1, :2, :2] = CHAIR, 7  # 4 voxels: dropped
    semantic[2, :3, :3], instance[2, :3, :3] = TABLE, 7  # same id, other class: own segment
    semantic[3, 0, :5] = WALL  # 5 voxels of stuff: dropped
    semantic[4, :4, :4] = 11  # floor: kept
    out_semantic, out_instance = merge_panoptic(
        semantic, instance, min_segment_voxels=9, fill_radius=None
    )
    assert (out_semantic[1] == 0).all() and (out_semantic[3] == 0).all()
    assert sorted(out_instance.unique().tolist()) == [0, 1, 2]
    assert len(out_instance[0, :3, :4].unique()) == 1 and len(out_instance[2, :3, :3].unique()) == 1
    assert (out_instance[4] == 0).all() and (out_semantic[4, :4, :4] == 11).all()
    assert scaled_min_segment_voxels(0.03) == 100 and scaled_min_segment_voxels(0.12) == 2


# The official scan (reference: hole filling), written out: each axis over -3 .. 2 sorted by
# |offset| (0, -1, 1, -2, 2, -3), nested x, y, z; not the Euclidean order.
OFFICIAL_AXIS = (0, -1, 1, -2, 2, -3)


def _naive_fill(labels: torch.Tensor, holes: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Hole filling of (g, g, g) int64 ``labels`` at bool ``holes`` by nested loops over
    OFFICIAL_AXIS, and how many holes took a label other than the one of their nearest
    (Euclidean) labelled neighbour."""
    g, lab = labels.shape[0], labels.tolist()
    filled, differ = labels.clone(), 0
    for i, j, k in holes.nonzero().tolist():
        found = []  # (squared distance, scan rank, label) of the labelled neighbours
        for dx in OFFICIAL_AXIS:
            for dy in OFFICIAL_AXIS:
                for dz in OFFICIAL_AXIS:
                    x, y, z = i + dx, j + dy, k + dz
                    if 0 <= x < g and 0 <= y < g and 0 <= z < g and lab[x][y][z] > 0:
                        found.append((dx * dx + dy * dy + dz * dz, len(found), lab[x][y][z]))
        if found:
            filled[i, j, k] = found[0][2]
            differ += found[0][2] != min(found)[2]
    return filled, differ


def test_fill_order_and_fill_holes_against_loop():
    order = fill_order(3)
    written = [(x, y, z) for x in OFFICIAL_AXIS for y in OFFICIAL_AXIS for z in OFFICIAL_AXIS]
    assert order.shape == (216, 3) and order.tolist() == [list(o) for o in written]
    gen = torch.Generator().manual_seed(2)
    labels = torch.randint(1, 4, (10, 10, 10), generator=gen)
    labels *= torch.rand(10, 10, 10, generator=gen) < 0.02  # 20 labelled voxels
    holes = (labels == 0) & (torch.rand(10, 10, 10, generator=gen) < 0.5)
    want, differ = _naive_fill(labels, holes)
    assert torch.equal(fill_holes(labels, holes, radius=3), want)
    # Measured: 458 of 500 holes filled, 42 without a labelled voxel in range; 58 of the filled
    # ones take another label than their nearest labelled voxel: the scan order decides.
    assert (want[holes] > 0).sum() > 400 and (want[holes] == 0).sum() > 20
    assert differ > 40


def test_panoptic_from_outputs_centers2d():
    semantic, offset, centers, classes = _two_chairs()
    semantic[8:16, 14, 12:15] = WALL
    logits = torch.nn.functional.one_hot(semantic, 13).permute(3, 0, 1, 2).float()
    geometry = torch.where(semantic > 0, 0.5, 3.0)[None]
    geometry[0, 9, 12, 13] = 0.5  # a chair-interior voxel predicted as surface with class 0 ...
    logits[:, 9, 12, 13] = torch.nn.functional.one_hot(torch.tensor(0), 13).float()
    outputs = {
        "occupancy3d": torch.ones(1, 1, G, G, G),
        "geometry": geometry[None],
        "semantic3d": logits[None],
        "offset3d": offset[None],
    }
    out = panoptic_from_outputs(
        outputs,
        grouping="centers2d",
        grid=GRID,
        centers=centers,
        center_classes=classes,
        min_segment_voxels=10,
    )
    assert out["instance"][9, 12, 13] == out["instance"][9, 11, 12] > 0  # ... gets filled
    assert sorted(out["instance"].unique().tolist()) == [0, 1, 2]
    assert (out["semantic"][8:16, 14, 12:15] == WALL).all()
    with pytest.raises(KeyError, match="center3d"):
        panoptic_from_outputs(outputs, grouping="centers3d")
