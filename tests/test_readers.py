"""Readers on the real 3D-Front / Matterport3D samples, and their errors on bad input."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch
from scipy.ndimage import map_coordinates

from buol.data.dataset_root import (
    DatasetInfo,
    dataset_frustum_mask,
    read_dataset_info,
    read_split,
    write_dataset_info,
)
from buol.data.io import DataError, write_npz
from buol.data.matterport import flip_xy
from buol.data.readers import RawFrame, frame_paths, read_frame, write_frame
from buol.geometry import FRONT3D_INTRINSICS, FrustumGrid, Intrinsics, scaled_grid

FRONT3D_FRAME = "front3d-sample/0007"
MATTERPORT_FRAME = "matterport-sample/4e8783c34d27454e95c4bedd4f62154f_1_4"
THINGS = (3, 5)


# ------------------------------------------------------------------------- real samples
@pytest.fixture(scope="module")
def front3d(reference_data) -> RawFrame:
    return read_frame(reference_data, FRONT3D_FRAME)


@pytest.fixture(scope="module")
def matterport(reference_data) -> RawFrame:
    return read_frame(reference_data, MATTERPORT_FRAME + ".mapped", dataset="matterport")


def test_front3d_sample_as_documented(front3d):
    f = front3d
    assert f.rgb.shape == (240, 320, 3) and f.rgb.dtype == np.uint8
    assert f.depth.dtype == np.float32 and 0.9169 < f.depth.min() < f.depth.max() < 3.4971
    assert f.semantic2d.dtype == f.instance3d.dtype == np.int64
    assert f.geometry.shape == (256,) * 3 and f.geometry.dtype == np.float32
    assert set(np.unique(f.semantic2d)) == {4, 5, 9, 10, 11}
    assert set(np.unique(f.instance3d)) == {0, 18, 23, 24, 26}
    assert set(np.unique(f.weighting)) == {1.0, 2.0, 5.0, 10.0}
    surface = f.geometry < 1
    assert surface.sum() == 65_740 and np.array_equal(f.semantic3d > 0, surface)
    assert (f.instance3d == 23).sum() == 19_437 and (f.instance2d == 23).sum() == 12_077
    assert f.intrinsics == FRONT3D_INTRINSICS and f.frustum_mask is None
    assert f.frame == FRONT3D_FRAME


def test_matterport_sample_is_flipped_into_the_front3d_convention(matterport, reference_data):
    m = matterport
    paths = frame_paths(reference_data, MATTERPORT_FRAME, "matterport")
    with np.load(paths["geometry"]) as archive:
        stored, outside = archive["data"], archive["mask"]
    np.testing.assert_array_equal(m.geometry, np.abs(stored[::-1, ::-1]))
    np.testing.assert_array_equal(m.frustum_mask, ~outside[::-1, ::-1])
    with np.load(paths["segmentation"]) as archive:
        np.testing.assert_array_equal(m.instance3d, archive["data"][1, ::-1, ::-1])
    assert m.frustum_mask.sum() == 3_000_069 and m.geometry.min() >= 0
    assert m.depth.max() == pytest.approx(22_702 / 4000) and (m.depth == 0).sum() == 3_776
    assert (m.intrinsics.fx, m.intrinsics.fy) == (269.42, 252.6984375)
    assert set(np.unique(m.semantic2d)) == {1, 2, 9, 10, 11, 12}
    assert m.frame == MATTERPORT_FRAME


def surface_on_depth(frame: RawFrame) -> dict[str, float]:
    """Project the GT surface voxels (df < 1) with a 160 x 120 ``FrustumGrid`` and compare with
    the GT depth and segmap resized to 160 x 120 by nearest neighbour (as both loaders do).

    Visible voxels are, per pixel, the projected surface voxels nearest the camera. Returns the
    median |depth error| of those in voxels, the fraction of them whose 3D category equals the
    segmap's, and that fraction over all surface voxels within 2 voxels of the GT depth (the
    reference's measure).
    """
    grid = FrustumGrid(intrinsics=frame.intrinsics.rescale(160, 120))
    proj = grid.projection
    depth = cv2.resize(frame.depth, (160, 120), interpolation=cv2.INTER_NEAREST)
    semantic = cv2.resize(
        frame.semantic2d.astype(np.int32), (160, 120), interpolation=cv2.INTER_NEAREST
    )
    depth = torch.from_numpy(depth).view(-1).double()
    semantic = torch.from_numpy(semantic).view(-1).long()
    surface = torch.from_numpy(frame.geometry).view(-1)[proj.voxel] < 1
    voxel, pixel, z = proj.voxel[surface], proj.pixel[surface], proj.depth[surface].double()
    nearest = torch.full((160 * 120,), torch.inf, dtype=torch.float64)
    nearest = nearest.scatter_reduce(0, pixel, z, "amin")
    valid = depth[pixel] > 0
    visible = (z == nearest[pixel]) & valid
    error = (z - depth[pixel]) / grid.voxel_size
    agree = torch.from_numpy(frame.semantic3d).view(-1)[voxel] == semantic[pixel]
    near = valid & (error.abs() < 2)
    return {
        "median_abs_error_voxels": error[visible].abs().median().item(),
        "median_error_voxels": error[visible].median().item(),
        "semantic_agreement_visible": agree[visible].double().mean().item(),
        "semantic_agreement_within_2_voxels": agree[near].double().mean().item(),
        "visible_voxels": int(visible.sum()),
    }


def depth_points_on_surface(frame: RawFrame) -> float:
    """Median GT distance field (voxels, trilinear) at the back-projected GT depth pixels."""
    grid = FrustumGrid(intrinsics=frame.intrinsics.rescale(160, 120))
    depth = cv2.resize(frame.depth, (160, 120), interpolation=cv2.INTER_NEAREST)
    v, u = np.nonzero(depth > 0)
    uv = torch.from_numpy(np.stack((u, v), -1)).double()
    ijk = grid.camera_to_voxel(grid.pixel_to_camera(uv, torch.from_numpy(depth[v, u])))
    return float(np.median(map_coordinates(frame.geometry, ijk.numpy().T, order=1)))


def _mirrored(frame: RawFrame) -> RawFrame:
    return dataclasses.replace(
        frame, geometry=flip_xy(frame.geometry), semantic3d=flip_xy(frame.semantic3d)
    )


@pytest.mark.parametrize(
    "name, limits",
    [
        # measured: median |error| 1.41 vox, agreement 0.894 / 0.958, depth points 0.48 vox
        ("front3d", {"error": 1.6, "visible": 0.87, "near": 0.94, "points": 0.6}),
        # measured: median |error| 1.68 vox, agreement 0.953 / 0.958, depth points 1.53 vox
        ("matterport", {"error": 1.9, "visible": 0.93, "near": 0.94, "points": 1.8}),
    ],
)
def test_surface_voxels_land_on_gt_depth_and_segmap(name, limits, request, record_property):
    """Our convention puts the GT surface on the GT depth map and segmap of both samples.

    The median |depth error| of the visible voxels is 1.41 (3D-Front) and 1.68 (Matterport)
    voxels, not below 1: the df < 1 shell is two voxels thick and the nearest voxel per pixel
    is its front face, seen obliquely on floors and walls (error ~ 1 / cos of the incidence).
    Matterport's surface also sits about one voxel in front of its sensor depth (median signed
    error -1.10 vs -0.67). The depth pixels themselves, back-projected, lie 0.48 voxels
    (median df) from the 3D-Front surface; Matterport's 1.53 reflects holes in its volume.
    The mirrored convention (volumes flipped in x and y) fails every measure.
    """
    frame = request.getfixturevalue(name)
    stats = surface_on_depth(frame)
    points = depth_points_on_surface(frame)
    for key, value in {**stats, "depth_point_df_voxels": points}.items():
        record_property(f"{name}_{key}", value)
    print(name, stats, "depth-point df", points)
    assert stats["visible_voxels"] > 10_000
    assert stats["median_abs_error_voxels"] < limits["error"]
    assert -1.5 < stats["median_error_voxels"] < 0
    assert stats["semantic_agreement_visible"] > limits["visible"]
    assert stats["semantic_agreement_within_2_voxels"] > limits["near"]
    assert points < limits["points"]
    wrong = surface_on_depth(_mirrored(frame))
    assert wrong["median_abs_error_voxels"] > 3 * stats["median_abs_error_voxels"]
    assert wrong["semantic_agreement_visible"] < 0.7
    assert depth_points_on_surface(_mirrored(frame)) > 5 * points


# ------------------------------------------------------------------------- hand-written frames
def tiny_frame(
    frame: str = "scene0/0001",
    dataset: str = "front3d",
    grid_size: int = 16,
    image_size: tuple[int, int] = (32, 24),
    seed: int = 0,
) -> RawFrame:
    """A small frame that satisfies every rule of ``buol.data.check``: geometry only inside the
    generated frustum, labels exactly on the df < 1 voxels, instance ids on things only."""
    rng = np.random.default_rng(seed)
    width, height = image_size
    k = FRONT3D_INTRINSICS.rescale(width, height)
    if dataset == "matterport":  # an off-centre camera, as Matterport's
        k = Intrinsics(k.fx * 0.97, k.fy * 0.91, k.cx - 0.3, k.cy + 0.6, width, height)
    grid = scaled_grid(k.rescale(width // 2, height // 2), grid_size)
    inside = grid.frustum_mask().numpy()
    surface = inside & (rng.random(inside.shape) < 0.2)
    geometry = np.full(inside.shape, 12.0, np.float32)
    geometry[inside] = rng.uniform(1.0, 11.0, inside.sum())
    geometry[surface] = rng.uniform(0.0, 0.99, surface.sum())
    semantic3d = np.where(surface, rng.choice([3, 5, 10, 11], inside.shape), 0)
    semantic2d = rng.choice([3, 5, 10, 11], (height, width))

    v, u = np.mgrid[0:height, 0:width]  # smooth, so that the JPEG round trip stays close
    rgb = np.stack((8 * u, 10 * v, 255 - 4 * (u + v)), -1).clip(0, 255).astype(np.uint8)

    def instances(semantic: np.ndarray) -> np.ndarray:
        return np.where(np.isin(semantic, THINGS), rng.integers(1, 4, semantic.shape), 0)

    return RawFrame(
        rgb=rgb,
        depth=(rng.integers(2000, 20000, (height, width)) / 4000).astype(np.float32),
        semantic2d=semantic2d,
        instance2d=instances(semantic2d),
        geometry=geometry,
        semantic3d=semantic3d,
        instance3d=instances(semantic3d),
        weighting=np.where(surface, 5.0, 1.0).astype(np.float32),
        intrinsics=k,
        frustum_mask=inside if dataset == "matterport" else None,
        frame=frame,
    )


def assert_frames_equal(a: RawFrame, b: RawFrame, rgb_atol: int = 0) -> None:
    for key, value in vars(a).items():
        other = getattr(b, key)
        if key == "rgb":
            assert np.abs(value.astype(int) - other).max() <= rgb_atol
        elif isinstance(value, np.ndarray):
            assert value.dtype == other.dtype and np.array_equal(value, other), key
        else:
            assert value == other, key


@pytest.mark.parametrize("dataset", ["front3d", "matterport"])
def test_write_then_read_round_trip(tmp_path, dataset):
    raw = tiny_frame(dataset=dataset, frame="s/img_1_2" if dataset == "matterport" else "s/0001")
    write_frame(tmp_path, raw, dataset)
    back = read_frame(tmp_path, raw.frame, dataset, image_size=(32, 24), grid_size=16)
    assert_frames_equal(raw, back, rgb_atol=16 if dataset == "matterport" else 0)  # JPEG


@pytest.fixture
def written(tmp_path) -> dict:
    raw = tiny_frame()
    write_frame(tmp_path, raw)
    return {"root": tmp_path, "raw": raw, "paths": frame_paths(tmp_path, raw.frame)}


def _read(written, **kwargs) -> RawFrame:
    return read_frame(written["root"], written["raw"].frame, **kwargs)


def _raises(written, key: str, match: str, error=DataError, **kwargs) -> None:
    with pytest.raises(error, match=match) as info:
        _read(written, **kwargs)
    assert str(written["paths"][key]) in str(info.value)


@pytest.mark.parametrize("key", ["rgb", "depth", "segmap", "geometry", "segmentation", "weighting"])
def test_missing_file_is_named(written, key):
    written["paths"][key].unlink()
    _raises(written, key, "missing file", FileNotFoundError)


@pytest.mark.parametrize("key", ["rgb", "depth", "segmap", "geometry"])
def test_corrupt_file_is_named(written, key):
    path = written["paths"][key]
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    _raises(written, key, "cannot|corrupt|truncated")


def test_corrupt_npz_content_is_named(written):
    write_npz(written["paths"]["weighting"], wrong_key=np.ones(3))
    _raises(written, "weighting", "missing key 'data'")


@pytest.mark.parametrize(
    "key, array, match",
    [
        ("segmentation", np.zeros((2, 16, 16, 15), np.int32), r"shape \(2, 16, 16, 15\)"),
        ("geometry", np.ones((16, 16, 8), np.float32), r"volume shape .* cubic"),
        ("segmap", np.zeros((24, 31, 2), np.uint32), r"shape \(24, 31, 2\)"),
        ("segmap", np.zeros((24, 32, 1), np.uint32), "1 channels"),
        ("geometry", np.ones((16,) * 3, np.int32), "dtype int32"),
        ("segmap", np.zeros((24, 32, 2), np.float32), "dtype float32"),
        ("weighting", -np.ones((16,) * 3, np.float32), "negative loss weights"),
        ("geometry", -np.ones((16,) * 3, np.float32), "negative values"),
        ("geometry", np.full((16,) * 3, np.nan, np.float32), "NaN"),
    ],
)
def test_bad_array_is_named(written, key, array, match):
    write_npz(written["paths"][key], data=array)
    _raises(written, key, match)


@pytest.mark.parametrize("key, channel", [("segmap", 0), ("segmentation", 0)])
def test_unknown_label_is_named(written, key, channel):
    raw = written["raw"]
    if key == "segmap":
        data = np.stack((raw.semantic2d, raw.instance2d), -1).astype(np.uint32)
        data[3, 4, channel] = 13
    else:
        data = np.stack((raw.semantic3d, raw.instance3d)).astype(np.int32)
        data[channel, 1, 2, 3] = 13
    write_npz(written["paths"][key], data=data)
    _raises(written, key, r"category ids outside 0\.\.12: \[13\]")


def test_depth_size_mismatch_and_expected_sizes(written):
    _raises(written, "rgb", r"\(32, 24\), but image_size expects \(64, 48\)", image_size=(64, 48))
    _raises(written, "geometry", r"\(16,\), but grid_size expects \(32,\)", grid_size=32)
    from buol.data.io import write_exr_depth

    write_exr_depth(written["paths"]["depth"], np.ones((12, 16), np.float32))
    _raises(written, "depth", r"depth shape is \(12, 16\), but the rgb image expects \(24, 32\)")


def test_dataset_json_sizes_and_intrinsic(written):
    root = written["root"]
    (root / "dataset.json").write_text(json.dumps({"image_size": [32, 24], "grid_size": 8}))
    _raises(written, "geometry", r"but dataset.json expects \(8,\)")
    matrix = [[30.0, 0, 15.5], [0, 31.0, 11.5], [0, 0, 1]]
    info = {"image_size": [32, 24], "grid_size": 16, "voxel_size": 0.48, "intrinsic": matrix}
    (root / "dataset.json").write_text(json.dumps(info))
    assert _read(written).intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, 32, 24)
    (root / "dataset.json").write_text("{not json")
    with pytest.raises(DataError, match="dataset.json"):
        _read(written)


def test_dataset_info_round_trip(tmp_path):
    assert read_dataset_info(tmp_path) == DatasetInfo()
    info = DatasetInfo((64, 48), 32, 0.24, None, 0.5, 5.5)
    write_dataset_info(tmp_path, info)
    assert read_dataset_info(tmp_path) == info
    (tmp_path / "dataset.json").write_text(json.dumps({"intrinsic": np.eye(3).tolist()}))
    with pytest.raises(DataError, match="dataset.json: .*needs image_size"):
        read_dataset_info(tmp_path)


def test_intrinsic_sources_in_order(written):
    root, raw = written["root"], written["raw"]
    assert _read(written).intrinsics == FRONT3D_INTRINSICS.rescale(32, 24)
    np.savetxt(root / "intrinsic.txt", [[20.0, 0, 16.0], [0, 21.0, 12.0], [0, 0, 1]])
    assert _read(written).intrinsics == Intrinsics(20.0, 21.0, 16.0, 12.0, 32, 24)
    per_frame = root / "scene0" / "intrinsic_0001.npy"
    np.save(per_frame, np.array([[25.0, 0, 15.0], [0, 26.0, 11.0], [0, 0, 1]]))
    assert _read(written).intrinsics == Intrinsics(25.0, 26.0, 15.0, 11.0, 32, 24)
    np.save(per_frame, np.array([[25.0, 0, 40.0], [0, 26.0, 11.0], [0, 0, 1]]))
    with pytest.raises(DataError, match="principal point .* outside the 32x24 image") as info:
        _read(written)
    assert str(per_frame) in str(info.value)
    # write_frame stores a camera that differs from the dataset-wide one per frame.
    other = dataclasses.replace(
        raw, frame="scene0/0002", intrinsics=Intrinsics(22, 22, 15, 11, 32, 24)
    )
    write_frame(root, other)
    assert read_frame(root, "scene0/0002").intrinsics == other.intrinsics


def test_read_split(tmp_path):
    with pytest.raises(FileNotFoundError, match="train_list.txt"):
        read_split(tmp_path, "train")
    (tmp_path / "train_list.txt").write_text("\n\n")
    with pytest.raises(DataError, match="lists no frames"):
        read_split(tmp_path, "train")
    (tmp_path / "test_list_3d.txt").write_text("a/b_1_2.mapped\nc/0001\n\n")
    assert read_split(tmp_path, "test") == ["a/b_1_2", "c/0001"]
    (tmp_path / "validation_list.txt").write_text("a/0001\nnoslash\n")
    with pytest.raises(DataError, match="line 2: frame 'noslash'"):
        read_split(tmp_path, "val")


def test_dataset_frustum_mask_file_or_generated(tmp_path):
    grid = scaled_grid(FRONT3D_INTRINSICS.rescale(16, 12), 16)
    np.testing.assert_array_equal(dataset_frustum_mask(tmp_path, grid), grid.frustum_mask())
    shipped = np.zeros((16,) * 3, bool)
    shipped[2:5, 3:9, 4:6] = True
    write_npz(tmp_path / "frustum_mask.npz", mask=shipped)
    np.testing.assert_array_equal(dataset_frustum_mask(tmp_path, grid), shipped)
    write_npz(tmp_path / "frustum_mask.npz", mask=shipped[:8])
    with pytest.raises(DataError, match=r"frustum_mask.npz: key 'mask' has shape \(8, 16, 16\)"):
        dataset_frustum_mask(tmp_path, grid)


def test_unknown_dataset_and_bad_frame_names(tmp_path):
    with pytest.raises(ValueError, match="unknown dataset 'scannet'"):
        read_frame(tmp_path, "a/0001", dataset="scannet")
    with pytest.raises(ValueError, match="<scene>/<frame>"):
        read_frame(tmp_path, "0001")
    with pytest.raises(ValueError, match="<id>_<angle>_<rot>"):
        read_frame(tmp_path, "scene/0001", dataset="matterport")
