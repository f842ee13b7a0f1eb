"""Validate a dataset in the 3D-Front / Matterport3D layout before training on it.

``python -m buol.data.check ROOT [--dataset front3d|matterport] [--splits train val test]``
reads every frame of every split with the strict readers (presence, keys, shapes, dtypes, NaN,
label ranges 0..12, size consistency) and then checks what a reader cannot see in one file:
the camera is plausible and its frustum fits the grid, the volume holds a surface, geometry
lies inside the frustum, thing voxels / pixels carry instance ids, and for 3D-Front that the
labelled voxels are exactly the surface voxels (df < 1) and stuff has 3D instance 0. Split
lists must exist, be non-empty and free of duplicates, and splits must not share frames. It
prints the frames checked and every problem with its file, and exits 1 on any problem.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path

import numpy as np
import torch.nn.functional as F
from tqdm import tqdm

from buol.classes import FRONT3D
from buol.data import front3d
from buol.data.dataset_root import read_dataset_info, read_split, split_frame
from buol.data.io import DataError, read_npz
from buol.data.readers import RawFrame, frame_paths, read_frame
from buol.geometry import FrustumGrid, Intrinsics

MAX_FOV_DEG = (20.0, 150.0)  # a pinhole camera outside this range is a unit or size mix-up
THINGS = np.array(FRONT3D.things)


@dataclass
class CheckReport:
    """Outcome of ``check_dataset``: distinct frames checked, frames per split, problems."""

    root: Path
    checked: int = 0
    frames: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def format(self) -> str:
        counts = ", ".join(f"{split} {n}" for split, n in self.frames.items())
        lines = [f"{self.root}: checked {self.checked} frames ({counts})"]
        if self.ok:
            lines.append("no problems found")
        else:
            lines.append(f"{len(self.problems)} problem(s):")
            lines += [f"  {problem}" for problem in self.problems]
        return "\n".join(lines)


def _frame_grid(root: Path, raw: RawFrame) -> FrustumGrid:
    """The frame's grid: lifting camera at half the image size; voxel size and depth range from
    dataset.json, else the paper's (7.68 m cube, 0.4-6 m)."""
    k, info = raw.intrinsics, read_dataset_info(root)
    lift = k.rescale(max(k.width // 2, 2), max(k.height // 2, 2))
    g = raw.geometry.shape[0]
    return FrustumGrid(
        intrinsics=lift,
        grid_size=g,
        voxel_size=info.voxel_size or 7.68 / g,
        depth_min=info.depth_min or 0.4,
        depth_max=info.depth_max or 6.0,
    )


@lru_cache(maxsize=8)
def _generated_frustum(lift: Intrinsics, grid: tuple[int, float, float, float]) -> np.ndarray:
    """The generated mask grown by one voxel (26-neighbourhood): the shipped 3D-Front mask
    differs from the generated one only on that band. ``grid``: size, voxel, depth range."""
    g, voxel, near, far = grid
    frustum = FrustumGrid(lift, grid_size=g, voxel_size=voxel, depth_min=near, depth_max=far)
    mask = frustum.frustum_mask()[None, None].float()
    return F.max_pool3d(mask, 3, stride=1, padding=1)[0, 0].bool().numpy()


def _camera_file(root: Path, frame: str, dataset: str) -> Path:
    """Where the frame's camera comes from (the rgb image for the built-in 3D-Front camera)."""
    paths = frame_paths(root, frame, dataset)
    if dataset == "matterport":
        return paths["intrinsic"]
    json_intrinsic = read_dataset_info(root).intrinsic is not None
    return front3d.intrinsic_source(root, *split_frame(frame), json_intrinsic) or paths["rgb"]


def _camera_problems(root: Path, raw: RawFrame, dataset: str) -> list[str]:
    k = raw.intrinsics
    fov = [math.degrees(2 * math.atan(n / (2 * f))) for n, f in ((k.width, k.fx), (k.height, k.fy))]
    where = _camera_file(root, raw.frame, dataset)
    if not all(MAX_FOV_DEG[0] <= a <= MAX_FOV_DEG[1] for a in fov):
        return [f"{where}: field of view {fov[0]:.1f} x {fov[1]:.1f} deg is implausible"]
    try:
        _frame_grid(root, raw)
    except ValueError as err:
        return [f"{where}: {err}"]
    return []


def _label_problems(raw: RawFrame, paths: dict[str, Path], dataset: str) -> list[str]:
    problems = []
    for name, semantic, instance in (
        ("segmap", raw.semantic2d, raw.instance2d),
        ("segmentation", raw.semantic3d, raw.instance3d),
    ):
        bare = int((np.isin(semantic, THINGS) & (instance == 0)).sum())
        if bare:
            problems.append(f"{paths[name]}: {bare} thing voxels/pixels have instance id 0")
    if dataset == "front3d":
        labelled, surface = raw.semantic3d > 0, raw.geometry < 1
        off, unlabelled = int((labelled & ~surface).sum()), int((surface & ~labelled).sum())
        if off or unlabelled:
            problems.append(
                f"{paths['segmentation']}: labels are not the surface (df < 1) of "
                f"{paths['geometry'].name}: {off} labelled off-surface, {unlabelled} unlabelled"
            )
        stuff = int(((raw.semantic3d >= 10) & (raw.instance3d > 0)).sum())
        if stuff:
            problems.append(f"{paths['segmentation']}: {stuff} stuff voxels have instance ids")
    return problems


def check_frame(
    root: str | Path, frame: str, dataset: str = "front3d", frustum: np.ndarray | None = None
) -> list[str]:
    """All problems of one frame, each message naming its file; [] when the frame is valid.

    Args:
        root: dataset root.
        frame: ``<scene>/<frame>``.
        dataset: ``"front3d"`` or ``"matterport"``.
        frustum: (G, G, G) bool dataset-wide mask from ``frustum_mask.npz`` (3D-Front), or None
            to generate it (then geometry may touch its one-voxel band).
    """
    root = Path(root)
    paths = frame_paths(root, frame, dataset)
    try:
        raw = read_frame(root, frame, dataset)
    except (FileNotFoundError, DataError) as err:
        return [str(err)]
    problems = _camera_problems(root, raw, dataset)
    if not (raw.depth > 0).any():
        problems.append(f"{paths['depth']}: no valid (> 0) depth pixel")
    surface = raw.geometry < 1
    if not surface.any():
        problems.append(f"{paths['geometry']}: no surface voxel (df < 1)")
    problems += _label_problems(raw, paths, dataset)
    if raw.frustum_mask is not None:
        inside = raw.frustum_mask
    elif frustum is not None:
        inside = frustum
    elif not problems:  # the generated mask needs a sane camera
        grid = _frame_grid(root, raw)
        key = (grid.grid_size, grid.voxel_size, grid.depth_min, grid.depth_max)
        inside = _generated_frustum(grid.intrinsics, key)
    else:
        return problems
    if inside.shape != raw.geometry.shape:
        return problems + [f"{root / 'frustum_mask.npz'}: shape {inside.shape} != the grid"]
    outside = int(((raw.geometry < raw.geometry.max()) & ~inside).sum())
    if outside:
        problems.append(f"{paths['geometry']}: {outside} voxels of geometry outside the frustum")
    return problems


def _split_problems(root: Path, splits: Sequence[str]) -> tuple[dict[str, list[str]], list[str]]:
    frames, problems, owner = {}, [], {}
    for split in splits:
        try:
            frames[split] = read_split(root, split)
        except (FileNotFoundError, DataError) as err:
            problems.append(str(err))
            continue
        repeated = [f for f, n in Counter(frames[split]).items() if n > 1]
        if repeated:
            problems.append(
                f"split {split!r}: {len(repeated)} duplicate frames, e.g. {repeated[0]}"
            )
        for frame in dict.fromkeys(frames[split]):
            if owner.setdefault(frame, split) != split:
                problems.append(f"frame {frame} is in splits {owner[frame]!r} and {split!r}")
    return frames, problems


def check_dataset(
    root: str | Path,
    dataset: str = "front3d",
    splits: Sequence[str] = ("train", "val", "test"),
    workers: int = 1,
    progress: bool = True,
) -> CheckReport:
    """Check every frame of every split (each frame once); see the module docstring."""
    root = Path(root)
    frames, problems = _split_problems(root, splits)
    report = CheckReport(
        root=root, frames={s: len(f) for s, f in frames.items()}, problems=problems
    )
    frustum, mask_path = None, root / "frustum_mask.npz"
    if dataset == "front3d" and mask_path.is_file():
        try:
            frustum = read_npz(mask_path, "mask", shape=(None,) * 3, dtypes=[np.bool_])
        except DataError as err:
            report.problems.append(str(err))
    unique = list(dict.fromkeys(f for split in frames.values() for f in split))
    task = partial(check_frame, root, dataset=dataset, frustum=frustum)
    bar = partial(tqdm, total=len(unique), desc="frames", unit="frame", disable=not progress)
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            results = list(bar(pool.map(task, unique, chunksize=8)))
    else:
        results = list(bar(map(task, unique)))
    report.checked = len(unique)
    for result in results:
        report.problems += result
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit status (0 = valid dataset)."""
    parser = argparse.ArgumentParser(prog="buol-check", description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="dataset root (scene folders, *_list.txt)")
    parser.add_argument("--dataset", choices=("front3d", "matterport"), default="front3d")
    parser.add_argument("--splits", nargs="+", default=["train", "val", "test"])
    parser.add_argument("--workers", type=int, default=1, help="processes reading frames")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args(argv)
    if not args.root.is_dir():
        print(f"{args.root}: not a directory", file=sys.stderr)
        return 2
    report = check_dataset(
        args.root, args.dataset, args.splits, args.workers, progress=not args.no_progress
    )
    print(report.format())
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
