"""The synthetic-rooms benchmark: format, geometry, determinism, atomicity, CLI (tiny scale)."""

from __future__ import annotations

import filecmp
import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from buol.data.dataset_root import read_split
from buol.data.io import read_exr_depth, read_rgb
from buol.data.readers import read_frame
from buol.data.synthetic import SyntheticParams, ensure_synthetic, generate_synthetic
from buol.data.synthetic import generate as gen
from buol.data.synthetic.cli import main
from buol.data.synthetic.frame import FrameSetup
from buol.data.synthetic.primitives import BOX
from buol.data.synthetic.raycast import camera_rays, normals, raycast
from buol.data.synthetic.scene import sample_camera, sample_scene
from buol.data.synthetic.voxelize import distance_field
from buol.geometry import FRONT3D_INTRINSICS, FrustumGrid

W, H, G = 64, 48, 32
# The 7.68 m cube and 0.4-6 m frustum of 3D-Front (the default is 5.76 m, 0.4-4.5 m).
TINY = dict(train=24, val=8, test=8, frames_per_scene=2, image_size=(W, H), grid_size=G,
            voxel_size=7.68 / G, depth_max=6.0)
FILES = ("rgb_{}.png", "depth_{}.exr", "segmap_{}.mapped.npz", "geometry_{}.npz",
         "segmentation_{}.mapped.npz", "weighting_{}.npz")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return generate_synthetic(tmp_path_factory.mktemp("syn") / "tiny", progress=False, **TINY)


def frames(root: Path) -> list[str]:
    return [f for split in ("train", "val", "test") for f in read_split(root, split)]


def npz(path: Path) -> np.ndarray:
    with np.load(path) as archive:
        assert archive.files == [("mask" if path.name == "frustum_mask.npz" else "data")]
        return archive[archive.files[0]]


def test_files_keys_shapes_dtypes(dataset):
    info = json.loads((dataset / "dataset.json").read_text())
    assert info["format"] == "front3d" and info["generator"] == "buol.synthetic"
    assert info["image_size"] == [W, H] and info["grid_size"] == G and info["voxel_size"] == 0.24
    assert np.allclose(info["intrinsic"], FRONT3D_INTRINSICS.rescale(W, H).matrix())
    assert info["splits"] == {"train": 24, "val": 8, "test": 8} and info["seed"] == 0
    names = {split: read_split(dataset, split) for split in ("train", "val", "test")}
    assert [len(v) for v in names.values()] == [24, 8, 8]
    scenes = [{f.split("/")[0] for f in v} for v in names.values()]
    assert not (scenes[0] & scenes[1] or scenes[0] & scenes[2] or scenes[1] & scenes[2])
    grid = FrameSetup((W, H), G, 0.24).grid
    assert np.array_equal(npz(dataset / "frustum_mask.npz"), grid.frustum_mask().numpy())
    scene, name = names["val"][1].split("/")
    folder = dataset / scene
    assert read_rgb(folder / f"rgb_{name}.png").shape == (H, W, 3)
    with OpenEXR.File(str(folder / f"depth_{name}.exr")) as exr:
        assert list(exr.channels()) == ["Z"]
        assert exr.header()["compression"] == OpenEXR.ZIP_COMPRESSION
    assert read_exr_depth(folder / f"depth_{name}.exr").dtype == np.float32
    expected = {"segmap": ((H, W, 2), np.uint32), "geometry": ((G, G, G), np.float64),
                "segmentation": ((2, G, G, G), np.int32), "weighting": ((G, G, G), np.int16)}
    for key, (shape, dtype) in expected.items():
        path = next(folder.glob(f"{key}_{name}*.npz"))
        array = npz(path)
        assert array.shape == shape and array.dtype == dtype, path.name


def test_same_layout_and_dtypes_as_the_reference_sample(dataset, reference_data):
    """Compare the .npy headers (no 256^3 volume is loaded) and the EXR channel layout."""

    def header(path: Path) -> tuple:
        with zipfile.ZipFile(path) as archive, archive.open(archive.namelist()[0]) as raw:
            version = np.lib.format.read_magic(raw)
            read = {(1, 0): np.lib.format.read_array_header_1_0}.get(
                version, np.lib.format.read_array_header_2_0)
            shape, _, dtype = read(raw)
            return archive.namelist(), len(shape), dtype, archive.infolist()[0].compress_type

    sample, ours = reference_data / "front3d-sample", dataset / "room_00000"
    for pattern in FILES[2:]:
        assert header(sample / pattern.format("0007")) == header(ours / pattern.format("0000"))
    for folder, name in ((sample, "0007"), (ours, "0000")):
        with OpenEXR.File(str(folder / f"depth_{name}.exr")) as exr:
            channel = exr.channels()["Z"]
            assert (list(exr.channels()), channel.pixels.dtype) == (["Z"], np.float32)


def test_labels_ids_and_weights_follow_the_3d_front_rules(dataset):
    mask = npz(dataset / "frustum_mask.npz")
    counts, occluded_things = [], 0
    setup = FrameSetup((W, H), G, 0.24)
    voxel, pixel, z = setup.projection
    for frame in frames(dataset):
        raw = read_frame(dataset, frame)
        df = raw.geometry
        assert df.min() > 0 and df.max() == 12.0 and np.all(df[~mask] == 12.0)
        labelled = raw.semantic3d > 0
        assert np.array_equal(labelled, df < 1), frame  # labels exactly on the surface band
        assert np.all(raw.instance3d[~labelled] == 0)
        thing3d = (raw.semantic3d >= 1) & (raw.semantic3d <= 9)
        assert np.all(raw.instance3d[thing3d] > 0) and np.all(raw.instance3d[~thing3d] == 0)
        stuff2d = (raw.semantic2d == 10) | (raw.semantic2d == 11)
        assert stuff2d.any() and np.all(raw.instance2d[stuff2d] > 0)
        thing2d = (raw.semantic2d >= 1) & (raw.semantic2d <= 9)
        ids = np.unique(raw.instance2d[thing2d])
        assert np.array_equal(ids, np.unique(raw.instance3d[thing3d])), frame
        for i in ids:  # one category per instance, the same in 2D and 3D
            assert len(set(raw.semantic2d[raw.instance2d == i]) | set(raw.semantic3d[
                raw.instance3d == i])) == 1
        counts.append(len(ids))
        weights = raw.weighting
        assert set(np.unique(weights)) <= {1, 2, 5, 10} and np.all(weights[~mask] == 1)
        assert np.array_equal(np.isin(weights, (5, 10)), (df < 3) & mask)
        behind = np.zeros(df.size, bool)
        behind[voxel] = z > raw.depth.ravel()[pixel]
        assert np.array_equal(np.isin(weights, (2, 10)).ravel(), behind & mask.ravel())
        # thing surface voxels more than a voxel behind what their pixel shows
        hidden = z > raw.depth.ravel()[pixel] + 0.24
        occluded_things += np.sum(hidden & thing3d.ravel()[voxel] & (df.ravel()[voxel] < 1))
    assert min(counts) >= 1 and max(counts) <= 12 and len(set(counts)) > 3
    assert occluded_things > 0  # backs of things that the image does not show


def test_every_category_appears_and_instances_repeat():
    setup = FrameSetup((W, H), G, 0.24)
    seen, repeated = set(), 0
    params = SyntheticParams(**{**TINY, "frames_per_scene": 1})
    for scene in range(40):
        frame = gen.render_frame(gen._scene(params, scene), np.random.default_rng([0, scene, 0]),
                                 setup)
        semantic, instance = frame.segmap[..., 0], frame.segmap[..., 1]
        cats = [semantic[instance == i][0] for i in np.unique(instance[(semantic >= 1) &
                                                                     (semantic <= 9)])]
        seen |= set(cats)
        repeated += len(cats) > len(set(cats))
    assert seen == set(range(1, 10)) and repeated >= 5


def test_category_colours_own_a_hue_band_and_stuff_stays_unsaturated():
    """colours=category: every thing slot but the books lies in its category's hue band (1/9 of
    the circle), saturated; walls and floor stay below every thing's saturation."""
    import colorsys

    from buol.data.synthetic.materials import STUFF_SATURATION, instance_materials, room_materials

    rng = np.random.default_rng(0)
    for category in range(1, 10):
        for _ in range(20):
            for slot, (rgb, _, _) in instance_materials(rng, category, "category").items():
                if slot == "books":
                    continue
                h, s, _ = colorsys.rgb_to_hsv(*rgb)
                centre = (category - 1) / 9
                assert min(abs(h - centre), 1 - abs(h - centre)) <= 0.03 + 1e-9, (category, slot)
                assert s >= 0.5 - 1e-9 > STUFF_SATURATION
    for _ in range(50):
        room = room_materials(rng, "category")
        assert all(colorsys.rgb_to_hsv(*room[k][0])[1] <= STUFF_SATURATION + 1e-9
                   for k in ("wall", "floor", "baseboard"))


@pytest.mark.parametrize("thickness", [0.02, 0.3])
def test_walls_and_floor_are_slabs_of_wall_thickness(thickness):
    """Every wall and floor box is wall_thickness thick and lies outside the room box, so its
    inner face is the room bound; the default (0.02 m) keeps both faces in one voxel."""
    from buol.classes import FLOOR, WALL

    params = SyntheticParams(**{**TINY, "wall_thickness": thickness})
    scene = gen._scene(params, 0)
    prims = scene.primitives
    # walls and floor span >= 2.5 m in two directions; baseboards are at most 10 cm high
    big = np.sort(prims.half, axis=1)[:, 1] > 1.0
    stuff = np.flatnonzero(np.isin(prims.semantic, (WALL, FLOOR)) & big)
    assert len(stuff) == 5
    np.testing.assert_allclose(2 * prims.half[stuff].min(1), thickness)
    lx, _, lz = scene.size
    for i in stuff:
        lo, hi = prims.centre[i] - prims.half[i], prims.centre[i] + prims.half[i]
        outside = (hi[0] <= 1e-9) | (lo[0] >= lx - 1e-9) | (hi[2] <= 1e-9) | (lo[2] >= lz - 1e-9)
        assert outside or hi[1] <= 1e-9  # a wall outside the box, or the floor below y = 0


def _naive_distance(prims, points):
    """Unsigned distance (metres) and nearest primitive by a loop over primitives, float64."""
    best, arg = np.full(len(points), np.inf), np.full(len(points), -1)
    for i in range(len(prims)):
        local = prims.to_local(i, points)
        half = prims.half[i]
        if prims.kind[i] == BOX:
            q = np.abs(local) - half
        else:
            q = np.stack([np.hypot(local[:, 0], local[:, 2]) - half[0],
                          np.abs(local[:, 1]) - half[1]], 1)
        d = np.linalg.norm(np.maximum(q, 0), axis=1) - np.minimum(q.max(1), 0)
        closer = d < best
        best[closer], arg[closer] = d[closer], i
    return best, arg


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_distance_field_matches_a_loop_over_primitives(seed):
    rng = np.random.default_rng(seed)
    scene = sample_scene(rng)
    camera = sample_camera(rng, scene)
    prims = scene.primitives.select(scene.primitives.solid)
    setup = FrameSetup((160, 120), 64, 0.12)
    field, nearest = distance_field(prims, camera, centre=setup.grid.centre, voxel_size=0.12,
                                    grid_size=64, bounds=setup.bounds, truncation=12.0)
    lo, hi = setup.bounds
    ijk = rng.integers(lo, hi + 1, size=(4000, 3))
    world = camera.position + setup.grid.voxel_to_camera(ijk).numpy() @ camera.rotation.T
    best, _ = _naive_distance(prims, world)
    got = field[tuple(ijk.T)]
    assert np.allclose(got, np.minimum(best / 0.12, 12.0), atol=1e-4)
    surface = got < 1
    assert surface.sum() > 50
    label = nearest[tuple(ijk.T)][surface]
    assert np.all(label >= 0) and np.all(nearest[field >= 1] == -1)
    # the labelled primitive is a nearest one (ties between touching parts are allowed)
    own, _ = _naive_distance(prims, world[surface])
    for n, (p, point) in enumerate(zip(label, world[surface])):
        d, _ = _naive_distance(prims.select([p]), point[None])
        assert abs(d[0] - own[n]) < 1e-5


def test_raycast_matches_sphere_tracing():
    """Depths from the slab / quadric intersections agree with marching the exact distance."""
    rng = np.random.default_rng(3)
    scene = sample_scene(rng)
    camera = sample_camera(rng, scene)
    k = FRONT3D_INTRINSICS.rescale(W, H)
    hits = raycast(scene.primitives, camera, k)
    rays = camera_rays(k, camera).reshape(3, -1).T
    pick = rng.choice(len(rays), 300, replace=False)
    t, converged = np.zeros(len(pick)), np.zeros(len(pick), bool)
    for _ in range(300):
        step, _ = _naive_distance(scene.primitives, camera.position + t[:, None] * rays[pick])
        converged |= step < 1e-9  # freeze: inside a solid the unsigned distance grows again
        t += np.where(converged, 0.0, step / np.linalg.norm(rays[pick], axis=1))
    assert converged.mean() > 0.9
    assert np.allclose(t[converged], hits.depth.ravel()[pick][converged], atol=1e-6)
    # normals: a step of 1 mm along the normal leaves the surface by 1 mm (away from edges)
    points = hits.points.reshape(-1, 3)[pick]
    off, _ = _naive_distance(scene.primitives,
                             points + 1e-3 * normals(scene.primitives, hits).reshape(-1, 3)[pick])
    assert np.mean(np.abs(off - 1e-3) < 1e-6) > 0.95
    _, nearest = _naive_distance(scene.primitives, camera.position + t[:, None] * rays[pick])
    same = scene.primitives.instance[nearest] == scene.primitives.instance[hits.index.ravel()[pick]]
    assert same[converged].mean() > 0.97  # the rest: hits exactly on a shared face


def test_3d_ground_truth_projects_onto_the_rendered_depth(dataset):
    setup = FrameSetup((W, H), G, 0.24)
    grid, k, s = setup.grid, setup.intrinsics, 0.24
    voxel, pixel, z = setup.projection
    v, u = np.mgrid[0:H, 0:W]
    medians, spread, agree_px, agree_vox = [], [], [], []
    for frame in frames(dataset)[::4]:
        raw = read_frame(dataset, frame)
        depth, semantic = raw.depth.ravel(), raw.semantic2d.ravel()
        # pixel -> voxel: the voxel nearest to each seen surface point is within half a diagonal
        xyz = np.stack([((u + 0.5 - k.cx) / k.fx).ravel() * depth,
                        ((v + 0.5 - k.cy) / k.fy).ravel() * depth, depth], -1)
        ijk = np.rint(grid.camera_to_voxel(xyz).numpy()).astype(int)
        inside = np.all((ijk >= 0) & (ijk < G), 1) & (semantic > 0)
        inside[inside] &= setup.frustum[tuple(ijk[inside].T)]
        assert np.all(raw.geometry[tuple(ijk[inside].T)] <= np.sqrt(3) / 2 + 1e-4), frame
        agree_px.append(np.mean(raw.semantic3d[tuple(ijk[inside].T)] == semantic[inside]))
        # voxel -> pixel: surface voxels near the depth map sit on it (the cut keeps the back
        # faces of thin parts, a voxel or more behind, out of the signed median)
        surface = raw.geometry.ravel()[voxel] < 0.5
        error = (z[surface] - depth[pixel[surface]]) / s
        visible = np.abs(error) < 1.0
        medians.append(np.median(error[visible]))
        spread.append(np.median(np.abs(error[visible])))
        agree_vox.append(np.mean(raw.semantic3d.ravel()[voxel[surface]][visible]
                                 == semantic[pixel[surface]][visible]))
    assert abs(np.median(medians)) < 0.2 and np.median(spread) < 0.5
    assert np.mean(agree_px) > 0.93 and np.mean(agree_vox) > 0.9


def test_same_seed_same_bytes_whatever_the_worker_count(dataset, tmp_path):
    small = {**TINY, "train": 6, "val": 2, "test": 2}
    one = generate_synthetic(tmp_path / "one", workers=1, progress=False, **small)
    two = generate_synthetic(tmp_path / "two", workers=2, progress=False, **small)
    listing = sorted(str(p.relative_to(one)) for p in one.rglob("*") if p.is_file())
    assert listing == sorted(str(p.relative_to(two)) for p in two.rglob("*") if p.is_file())
    match, mismatch, errors = filecmp.cmpfiles(one, two, listing, shallow=False)
    assert not mismatch and not errors and len(match) == 6 * 10 + 5
    # the same frames as in the bigger dataset: a frame depends on its indices only
    assert filecmp.cmp(one / "room_00001/geometry_0001.npz",
                       dataset / "room_00001/geometry_0001.npz", shallow=False)
    other = generate_synthetic(tmp_path / "other", progress=False, **{**small, "seed": 1})
    assert not filecmp.cmp(one / "room_00000/rgb_0000.png", other / "room_00000/rgb_0000.png",
                           shallow=False)


def _siblings(root: Path) -> list[Path]:
    return [p for p in root.parent.iterdir() if p.name.startswith(f".{root.name}.")]


def test_failure_mid_way_leaves_root_absent_or_intact(tmp_path, monkeypatch):
    root, small = tmp_path / "syn", {**TINY, "train": 6, "val": 0, "test": 0}
    calls = []
    original = gen.write_frame

    def failing(*args):
        calls.append(1)
        if len(calls) == 4:
            raise RuntimeError("disk full")
        original(*args)

    monkeypatch.setattr(gen, "write_frame", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        generate_synthetic(root, progress=False, **small)
    assert not root.exists() and not _siblings(root)
    monkeypatch.setattr(gen, "write_frame", original)
    generate_synthetic(root, progress=False, **small)
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    calls.clear()
    monkeypatch.setattr(gen, "write_frame", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        generate_synthetic(root, progress=False, **{**small, "seed": 5})
    assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before
    assert not _siblings(root)


def test_killed_run_leaves_no_dataset_and_rerun_works(tmp_path):
    root = tmp_path / "syn"
    cmd = [sys.executable, "-m", "buol.data.synthetic", "--root", str(root), "--train", "400",
           "--val", "0", "--test", "0", "--workers", "1", "--image-size", "64", "48",
           "--grid-size", "32", "--quiet"]
    proc = subprocess.Popen(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 60
    while time.time() < deadline and not any(p.rglob("*.npz") for p in _siblings(root)):
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert _siblings(root) and not root.exists()  # partial output only in the hidden sibling
    assert main(["--root", str(root), "--train", "2", "--val", "1", "--test", "1",
                 "--image-size", "64", "48", "--grid-size", "32", "--workers", "1", "--quiet"]) == 0
    assert len(read_split(root, "train")) == 2 and not _siblings(root)
    read_frame(root, read_split(root, "test")[0])


def test_ensure_reuses_matching_and_replaces_stale_datasets(tmp_path, monkeypatch):
    small = {**TINY, "train": 2, "val": 1, "test": 1}
    root = ensure_synthetic(tmp_path / "syn", progress=False, **small)
    stamp = (root / "dataset.json").stat().st_mtime_ns

    def forbidden(*args, **kwargs):
        raise AssertionError("regenerated a matching dataset")

    monkeypatch.setattr(gen, "generate_synthetic", forbidden)
    assert ensure_synthetic(root, progress=False, **small) == root
    monkeypatch.undo()
    ensure_synthetic(root, progress=False, **{**small, "train": 3})
    assert len(read_split(root, "train")) == 3
    assert (root / "dataset.json").stat().st_mtime_ns > stamp
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("not a dataset")
    with pytest.raises(FileExistsError, match="not a buol.synthetic dataset"):
        ensure_synthetic(tmp_path / "mine", progress=False, **small)


@pytest.mark.parametrize(
    ("params", "message"),
    [({"image_size": (63, 48)}, "image_size"), ({"train": -1}, "train=-1"),
     ({"train": 0, "val": 0, "test": 0}, "> 0 frames"),
     ({"grid_size": 32, "voxel_size": 0.1}, "does not fit"), ({"colour": 3}, "colour"),
     ({"seed": -2}, "seed=-2"), ({"image_size": (64, 48, 3)}, "image_size"),
     ({"colours": "rainbow"}, "colours='rainbow'"), ({"wall_thickness": 0.0}, "wall_thickness")],
)
def test_bad_parameters_are_named(params, message, tmp_path):
    with pytest.raises((ValueError, TypeError), match=message):
        generate_synthetic(tmp_path / "x", progress=False, **{**TINY, **params})
    assert not (tmp_path / "x").exists()


def test_cli_writes_a_readable_dataset(tmp_path, capsys):
    root = tmp_path / "cli"
    assert main(["--root", str(root), "--train", "2", "--val", "1", "--test", "1", "--seed", "3",
                 "--image-size", "64", "48", "--grid-size", "32", "--quiet"]) == 0
    assert str(root) in capsys.readouterr().out
    info = json.loads((root / "dataset.json").read_text())
    assert info["seed"] == 3 and info["image_size"] == [64, 48] and info["grid_size"] == 32
    raw = read_frame(root, read_split(root, "val")[0], image_size=(64, 48), grid_size=32)
    assert raw.intrinsics.width == 64 and raw.rgb.std() > 5


def test_frustum_grid_convention_is_the_lifting_grid():
    """The voxel <-> camera centre moves with the resolution; the files use the lifting one."""
    setup = FrameSetup((160, 120), 64, 0.12)
    lifting = FrustumGrid(FRONT3D_INTRINSICS.rescale(80, 60), grid_size=64, voxel_size=0.12)
    assert np.allclose(setup.grid.centre, lifting.centre)
    assert np.array_equal(setup.frustum, lifting.frustum_mask().numpy())


def test_parallel_generation_after_torch_ran_multithreaded(tmp_path):
    """train.py generates the data after torch has used its OpenMP pool; forked workers must
    not hang on it (they did before the pool initializer made them single-threaded)."""
    code = (
        "import torch; torch.set_num_threads(2); x = torch.randn(1000, 1000); (x @ x).sum()\n"
        "from buol.data.synthetic import ensure_synthetic\n"
        f"ensure_synthetic({str(tmp_path / 's')!r}, train=4, val=2, test=2, seed=0, workers=2,"
        " progress=False, frames_per_scene=2)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], timeout=180, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    assert (tmp_path / "s" / "dataset.json").is_file()
