"""The dataset validator on tiny hand-written datasets (32^3 grid, 64 x 48 images)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
from test_readers import tiny_frame  # the frame builder shared with the reader tests

from buol.data.check import check_dataset, check_frame, main
from buol.data.io import write_npy, write_npz
from buol.data.readers import RawFrame, frame_paths, write_frame
from buol.geometry import FRONT3D_INTRINSICS, scaled_grid

SPLITS = {"train": ["a/0000", "a/0001"], "val": ["b/0000"], "test": ["c/0000"]}
MP_SPLITS = {"train": ["s1/img0_1_2", "s1/img0_1_3"], "val": ["s2/img1_0_0"]}


def _write(root: Path, splits: dict[str, list[str]], dataset: str = "front3d") -> None:
    for seed, frame in enumerate(f for frames in splits.values() for f in frames):
        raw = tiny_frame(frame, dataset, grid_size=32, image_size=(64, 48), seed=seed)
        write_frame(root, raw, dataset)
    for split, frames in splits.items():
        (root / f"{split}_list.txt").write_text("\n".join(frames) + "\n")


@pytest.fixture
def front3d_root(tmp_path) -> Path:
    _write(tmp_path, SPLITS)
    return tmp_path


def _problems(root: Path, **kwargs) -> list[str]:
    return check_dataset(root, progress=False, **kwargs).problems


def test_valid_dataset_passes(front3d_root, capsys):
    assert main([str(front3d_root), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "checked 4 frames (train 2, val 1, test 1)" in out and "no problems found" in out


def test_valid_matterport_dataset_passes(tmp_path):
    _write(tmp_path, MP_SPLITS, "matterport")
    report = check_dataset(tmp_path, "matterport", splits=("train", "val"), progress=False)
    assert report.ok and report.checked == 3, report.format()


def test_parallel_check_finds_the_same_problems(front3d_root):
    frame_paths(front3d_root, "a/0001")["weighting"].unlink()
    serial = _problems(front3d_root)
    assert serial == _problems(front3d_root, workers=2) and len(serial) == 1


def test_broken_dataset_fails_naming_the_file(front3d_root, capsys):
    path = frame_paths(front3d_root, "b/0000")["segmap"]
    path.write_bytes(b"not a zip")
    assert main([str(front3d_root), "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "1 problem(s)" in out and f"{path}: not a zip archive" in out


def _break(raw: RawFrame, change: str) -> RawFrame:
    """A copy of ``raw`` with exactly one rule of the validator violated."""
    sem3, ins3, geo = raw.semantic3d.copy(), raw.instance3d.copy(), raw.geometry.copy()
    ins2, depth = raw.instance2d.copy(), raw.depth.copy()
    thing = tuple(np.argwhere(np.isin(sem3, (3, 5)))[0])
    stuff = tuple(np.argwhere(sem3 == 10)[0])
    if change == "off_surface":
        sem3[tuple(np.argwhere((geo > 2) & (geo < 12))[0])] = 10
    elif change == "unlabelled":
        sem3[stuff] = 0
    elif change == "bare_thing":
        ins3[thing] = 0
    elif change == "bare_thing_2d":
        ins2[tuple(np.argwhere(ins2 > 0)[0])] = 0
    elif change == "stuff_instance":
        ins3[stuff] = 7
    elif change == "outside":
        geo[0, 0, 0] = 5.0  # k = 0 lies in front of the camera's near plane, far from the band
    elif change == "no_depth":
        depth[:] = 0
    return dataclasses.replace(
        raw, semantic3d=sem3, instance3d=ins3, geometry=geo, instance2d=ins2, depth=depth
    )


@pytest.mark.parametrize(
    "change, file, match",
    [
        ("off_surface", "segmentation", "labels are not the surface .* 1 labelled off-surface"),
        ("unlabelled", "segmentation", "0 labelled off-surface, 1 unlabelled"),
        ("bare_thing", "segmentation", "1 thing voxels/pixels have instance id 0"),
        ("bare_thing_2d", "segmap", "1 thing voxels/pixels have instance id 0"),
        ("stuff_instance", "segmentation", "1 stuff voxels have instance ids"),
        ("outside", "geometry", "1 voxels of geometry outside the frustum"),
        ("no_depth", "depth", r"no valid \(> 0\) depth pixel"),
    ],
)
def test_semantic_problems_name_the_file(front3d_root, change, file, match):
    raw = tiny_frame("a/0001", grid_size=32, image_size=(64, 48), seed=1)
    write_frame(front3d_root, _break(raw, change))
    problems = _problems(front3d_root)
    assert len(problems) == 1, problems
    assert problems[0].startswith(str(frame_paths(front3d_root, "a/0001")[file]))
    assert re.search(match, problems[0]), problems[0]


def test_implausible_camera_is_named(front3d_root):
    path = front3d_root / "a" / "intrinsic_0000.npy"
    write_npy(path, np.array([[5.0, 0, 31.5], [0, 5.0, 23.5], [0, 0, 1]]))
    problems = _problems(front3d_root)
    assert len(problems) == 1 and "field of view" in problems[0], problems
    assert problems[0].startswith(f"{path}: field of view 162.2 x 156.5 deg is implausible")


def test_split_problems(front3d_root):
    (front3d_root / "val_list.txt").write_text("b/0000\nb/0000\na/0000\n")
    (front3d_root / "test_list.txt").unlink()
    problems = _problems(front3d_root)
    assert any("split 'val': 1 duplicate frames, e.g. b/0000" in p for p in problems)
    assert any("frame a/0000 is in splits 'train' and 'val'" in p for p in problems)
    assert any("no list for split 'test'" in p and "test_list.txt" in p for p in problems)
    assert len(problems) == 3, problems


def test_shipped_frustum_mask_is_used_strictly(front3d_root):
    grid = scaled_grid(FRONT3D_INTRINSICS.rescale(32, 24), 32)
    mask = grid.frustum_mask().numpy()
    write_npz(front3d_root / "frustum_mask.npz", mask=mask)
    assert _problems(front3d_root) == []
    eroded = mask.copy()
    eroded[:, :, : np.argwhere(mask)[:, 2].min() + 1] = False  # drop the nearest slice
    write_npz(front3d_root / "frustum_mask.npz", mask=eroded)
    problems = _problems(front3d_root)
    assert problems and all("voxels of geometry outside the frustum" in p for p in problems)
    write_npz(front3d_root / "frustum_mask.npz", mask=mask[:16])
    problems = _problems(front3d_root)
    assert any("frustum_mask.npz" in p and "shape" in p for p in problems)


def test_check_frame_reports_read_errors(front3d_root):
    path = frame_paths(front3d_root, "c/0000")["geometry"]
    path.unlink()
    expected = f"{path}: missing file (expected a .npz archive with key 'data')"
    assert check_frame(front3d_root, "c/0000") == [expected]


def test_missing_root_exits_2(tmp_path, capsys):
    assert main([str(tmp_path / "nope")]) == 2
    assert "not a directory" in capsys.readouterr().err
