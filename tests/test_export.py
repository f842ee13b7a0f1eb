"""The exporter (``buol.export``) on ground-truth volumes: meshes, colours, atomic writes.

Ground truth goes through the same exporter as predictions (``predict.py input=data
export_gt=true``), so a GT surface is the reference its meshes are checked against: on a tiny
synthetic split and on the real 3D-Front sample of ``../shared`` (skipped when absent).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from hydra import compose, initialize_config_dir
from PIL import Image

from buol.export import export_frame, output_paths, surface_mesh
from buol.geometry import FrustumGrid, Intrinsics
from buol.lit.visual import PALETTE
from buol.predict.run import predict

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = [
    "data.synthetic.train=2", "data.synthetic.val=1", "data.synthetic.test=2",
    "data.image_size=[64,48]", "data.grid_size=32", "data.voxel_size=0.24",
    "data.num_planes=25", "data.batch_size=2", "data.num_workers=0",
]  # fmt: skip


def compose_predict(tmp: Path, *overrides: str):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        return compose("predict", overrides=[f"paths.root_dir={tmp}", f"out={tmp}/out",
                                             "paths.output_dir=unused", *overrides])  # fmt: skip


def load_ply(path: Path) -> trimesh.Trimesh:
    mesh = trimesh.load(path, file_type="ply", process=False)
    assert isinstance(mesh, trimesh.Trimesh), f"{path} holds no mesh"
    return mesh


def grid_of(record: dict) -> FrustumGrid:
    """The frame's grid from the camera and grid fields of its JSON file."""
    cam = {k: record["camera"][k] for k in ("fx", "fy", "cx", "cy", "width", "height")}
    grid = record["grid"]
    near, far = grid["depth_range_m"]
    return FrustumGrid(Intrinsics(**cam), grid_size=grid["grid_size"],
                       voxel_size=grid["voxel_size_m"], depth_min=near, depth_max=far)


@pytest.fixture(scope="module")
def tiny_gt(tmp_path_factory) -> Path:
    """GT exports of the 2 test frames of a tiny synthetic benchmark."""
    tmp = tmp_path_factory.mktemp("export")
    cfg = compose_predict(tmp, *TINY, "input=data", "export_gt=true")  # data under root_dir
    assert predict(cfg) == []
    return tmp / "out"


def test_gt_meshes_load_lie_in_the_frustum_and_use_the_palette(tiny_gt):
    npz_files = sorted(tiny_gt.glob("*/*.npz"))
    assert len(npz_files) == 2
    for path in npz_files:
        stem = path.with_suffix("")
        record = json.loads(stem.with_suffix(".json").read_text())
        grid = grid_of(record)
        volumes = np.load(path)
        assert np.array_equal(grid.centre, record["grid"]["centre_voxels"])
        semantic_mesh = load_ply(Path(f"{stem}_semantic.ply"))
        instance_mesh = load_ply(Path(f"{stem}_instances.ply"))
        assert len(semantic_mesh.vertices) > 100
        assert np.allclose(semantic_mesh.vertices, instance_mesh.vertices)
        # Inside the camera frustum: in front of the camera, projecting into the image
        # (within one voxel of its border: vertices sit between voxel centres).
        uv, z = grid.camera_to_pixel(semantic_mesh.vertices)
        slack = grid.voxel_size
        assert z.min() >= grid.depth_min - slack and z.max() <= grid.depth_max + slack
        margin = 1.0 + slack * grid.intrinsics.fx / z.min()
        assert uv[:, 0].min() >= -margin and uv[:, 0].max() <= grid.intrinsics.width + margin
        assert uv[:, 1].min() >= -margin and uv[:, 1].max() <= grid.intrinsics.height + margin
        # Vertex colours are exactly the palette colours of the categories on the surface.
        colors = {tuple(c) for c in semantic_mesh.visual.vertex_colors[:, :3].tolist()}
        surface = volumes["semantic"][volumes["geometry"] < 1]
        present = set(np.unique(surface[surface > 0]).tolist())
        assert colors == {tuple(PALETTE[c].tolist()) for c in present}
        # Segments: one record per GT segment, voxel counts add up.
        segments = record["segments"]
        assert sum(s["voxels"] for s in segments) == int((volumes["semantic"] > 0).sum())
        assert {s["category"] for s in segments} == set(np.unique(volumes["semantic"])) - {0}


def test_preview_is_a_full_size_picture(tiny_gt):
    png = sorted(tiny_gt.glob("*/*.png"))[0]
    with Image.open(png) as image:
        assert image.width >= 640 and image.height >= 360
        pixels = np.asarray(image.convert("RGB"))
    packed = pixels.astype(np.uint32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.uint32)
    assert len(np.unique(packed)) > 100  # panels drawn, not blank


def _wall_patch(distance: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """A 10 x 10 wall patch at ``distance`` voxels in a small grid: (semantic, geometry, the
    other ``export_frame`` arguments)."""
    grid = FrustumGrid(Intrinsics(55.4, 55.4, 31.5, 23.5, 64, 48), grid_size=32, voxel_size=0.24)
    semantic = np.zeros(grid.shape, np.int64)
    semantic[10:20, 10:20, 12] = 10
    geometry = np.where(semantic > 0, distance, 3.0).astype(np.float32)
    common = dict(grid=grid, things=tuple(range(1, 10)), image=np.zeros((48, 64, 3), np.uint8),
                  panoptic2d=(np.zeros((24, 32), int), np.zeros((24, 32), int)),
                  depth=np.ones((24, 32), np.float32), meta={})  # fmt: skip
    return semantic, geometry, common


def test_a_failing_export_leaves_no_file(tmp_path):
    semantic, geometry, common = _wall_patch(0.2)
    bad = {"semantic": semantic + 20, "instance": semantic * 0, "geometry": geometry}
    with pytest.raises(ValueError, match="categories must be 0..12"):
        export_frame(tmp_path, "scene/frame", volumes=bad, **common)
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]
    good = {"semantic": semantic, "instance": semantic * 0, "geometry": geometry}
    written = export_frame(tmp_path, "scene/frame", volumes=good, **common)
    assert set(written.values()) == set(output_paths(tmp_path, "scene/frame").values())
    assert sorted(p.name for p in (tmp_path / "scene").iterdir()) == sorted(
        p.name for p in written.values()
    )  # no temporary file left beside them


def test_mesh_vertices_follow_the_grid_transform():
    """A single labelled plane of voxels at depth index k: its mesh lies at that depth."""
    grid = FrustumGrid(Intrinsics(55.4, 55.4, 31.5, 23.5, 64, 48), grid_size=32, voxel_size=0.24)
    semantic = np.zeros(grid.shape, np.int64)
    semantic[8:24, 8:24, 15] = 11
    k = np.arange(32)[None, None, :]
    geometry = np.broadcast_to(np.abs(k - 15.0), grid.shape).astype(np.float32)
    mesh = surface_mesh(geometry, semantic, semantic * 0, grid, level=0.5)
    z = (np.array([14.5, 15.5]) - grid.centre[2]) * grid.voxel_size  # the two sheets, df = 0.5
    assert len(mesh.vertices) and np.all(np.isclose(mesh.vertices[:, 2:], z).any(axis=1))
    assert set(mesh.semantic.tolist()) == {11}
    flat = torch.as_tensor(mesh.vertices)
    back = grid.camera_to_voxel(flat).numpy()
    assert back[:, 0].min() >= 8 - 2 and back[:, 0].max() <= 23 + 2  # label radius 2


def _sample_root(reference_data: Path, tmp: Path) -> Path:
    root = tmp / "front3d"
    root.mkdir()
    (root / "scene").symlink_to(reference_data / "front3d-sample")
    (root / "frustum_mask.npz").symlink_to(reference_data / "frustum_mask.npz")
    (root / "test_list.txt").write_text("scene/0007\n")
    return root


def test_export_gt_of_the_real_3d_front_sample(reference_data, tmp_path, record_property):
    """Meshes of the real sample's GT lie on its surface and project onto its depth map."""
    root = _sample_root(reference_data, tmp_path)
    cfg = compose_predict(tmp_path, "data=front3d", f"data.root={root}", "data.num_workers=0",
                          "input=data", "export_gt=true", "preview=false")  # fmt: skip
    assert predict(cfg) == []
    stem = tmp_path / "out" / "scene" / "0007"
    record = json.loads(stem.with_suffix(".json").read_text())
    grid = grid_of(record)
    vertices = load_ply(Path(f"{stem}_semantic.ply")).vertices
    geometry = np.load(stem.with_suffix(".npz"))["geometry"]
    # On the GT surface: the distance field at each vertex (trilinear) is below one voxel ...
    ijk = grid.camera_to_voxel(vertices).numpy()
    df = _trilinear(geometry, ijk)
    assert record["mesh_level_voxels"] == 0.5 and df.max() < 1.0
    # ... and the mirrored convention puts them far from it (the check can fail).
    mirrored = _trilinear(geometry, np.stack([255 - ijk[:, 0], 255 - ijk[:, 1], ijk[:, 2]], 1))
    assert np.median(mirrored) > 2.0
    # Onto the GT depth (160 x 120, nearest, as in the README): per pixel the nearest vertex.
    from buol.data.readers import read_exr_depth

    depth = read_exr_depth(reference_data / "front3d-sample" / "depth_0007.exr")
    depth = depth[:: depth.shape[0] // grid.intrinsics.height, :: depth.shape[1] // 160]
    uv, z = grid.camera_to_pixel(vertices)
    u, v, z = uv[:, 0].floor().long(), uv[:, 1].floor().long(), z.numpy()
    ok = ((u >= 0) & (u < 160) & (v >= 0) & (v < 120)).numpy()
    pixel = (v * 160 + u).numpy()[ok]
    nearest = np.full(160 * 120, np.inf)
    np.minimum.at(nearest, pixel, z[ok])
    seen = np.isfinite(nearest) & (depth.reshape(-1) > 0)
    error = (nearest[seen] - depth.reshape(-1)[seen]) / grid.voxel_size
    record_property("median_abs_depth_error_voxels", float(np.median(np.abs(error))))
    record_property("median_signed_depth_error_voxels", float(np.median(error)))
    # README: 1.41 voxels for the visible df < 1 voxels (signed -0.67); measured 1.09 (-0.67).
    assert np.median(np.abs(error)) <= 1.41


def _trilinear(volume: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    from scipy.ndimage import map_coordinates

    return map_coordinates(volume, ijk.T, order=1, mode="nearest")


def test_ply_round_trip_keeps_colours(tmp_path):
    grid = FrustumGrid(Intrinsics(55.4, 55.4, 31.5, 23.5, 64, 48), grid_size=32, voxel_size=0.24)
    semantic = np.zeros(grid.shape, np.int64)
    semantic[8:16, 8:16, 12:16] = 3
    instance = (semantic > 0).astype(np.int64) * 2
    geometry = np.where(semantic > 0, 0.0, 3.0).astype(np.float32)
    mesh = surface_mesh(geometry, semantic, instance, grid)
    data = mesh.trimesh("instance").export(file_type="ply")
    back = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    assert len(back.vertices) == len(mesh.vertices)
    from buol.export.palette import INSTANCE_COLORS

    assert {tuple(c) for c in back.visual.vertex_colors[:, :3].tolist()} == {
        tuple(INSTANCE_COLORS[1].tolist())
    }


def test_a_distance_field_above_the_level_is_reported(tmp_path, caplog):
    """A prediction whose df never drops below ``level`` has labels but no mesh: the export
    still writes every file and says which level would give a mesh."""
    semantic, geometry, common = _wall_patch(0.57)
    volumes = {"semantic": semantic, "instance": semantic * 0, "geometry": geometry}
    with caplog.at_level("WARNING", logger="buol.export.writer"):
        written = export_frame(tmp_path, "f", volumes=volumes, level=0.5, **common)
    assert "100 labelled voxels but no mesh at level=0.5" in caplog.text
    assert "smallest distance is 0.57" in caplog.text and "level=1.0" in caplog.text
    assert all(p.is_file() for p in written.values())
    caplog.clear()
    with caplog.at_level("WARNING", logger="buol.export.writer"):
        export_frame(tmp_path / "one", "f", volumes=volumes, level=1.0, **common)
    assert "no mesh" not in caplog.text
