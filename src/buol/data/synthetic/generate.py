"""Generate the synthetic benchmark on disk in the 3D-Front layout, atomically and in parallel.

Layout under ``root``: ``<scene>/{rgb_<f>.png, depth_<f>.exr, segmap_<f>.mapped.npz,
geometry_<f>.npz, segmentation_<f>.mapped.npz, weighting_<f>.npz}`` per frame,
``{train,val,test}_list.txt``, ``frustum_mask.npz`` and, written last, ``dataset.json``.
Scenes are ``room_<5 digits>`` numbered across the splits (train first), frames ``<4 digits>``.
Scene ``n`` is drawn from the seed sequence (seed, n) and its frame ``f`` from (seed, n, f), so
every file depends on the seed and its own indices only, never on the worker count or order.

The dataset is built in a hidden sibling folder and renamed onto ``root`` at the very end; an
interrupted run leaves ``root`` as it was (absent, or the previous dataset).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from tqdm import tqdm

from buol.data.io import write_exr_depth, write_npz, write_rgb
from buol.data.readers import frame_paths
from buol.data.synthetic.frame import FrameSetup, render_frame
from buol.data.synthetic.scene import Scene, sample_scene

VERSION = 1
GENERATOR = "buol.synthetic"
SPLITS = ("train", "val", "test")
WEIGHTING_RULE = ("5 where df < 3 voxels else 1; x2 where the voxel lies behind the rendered "
                  "surface of its pixel (occluded); 1 outside the frustum")


@dataclass(frozen=True)
class SyntheticParams:
    """Everything that determines the dataset's content (validated on construction).

    Args:
        train, val, test: frames per split (split by scene).
        seed: global seed.
        image_size: (W, H) of the images.
        grid_size: G voxels per axis.
        voxel_size: metres; None = 7.68 / G (the paper's 7.68 m cube).
        frames_per_scene: views per room.
        truncation: distance-field cap, voxels.
        depth_min, depth_max: frustum depth range, metres.
        ceiling: render a ceiling (2D only, semantic 0).
    """

    train: int = 1000
    val: int = 200
    test: int = 200
    seed: int = 0
    image_size: tuple[int, int] = (160, 120)
    grid_size: int = 64
    voxel_size: float | None = None
    frames_per_scene: int = 5
    truncation: float = 12.0
    depth_min: float = 0.4
    depth_max: float = 6.0
    ceiling: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        if self.voxel_size is None:
            object.__setattr__(self, "voxel_size", 7.68 / self.grid_size)
        problems = [f"{name}={n} must be >= 0" for name, n in self.splits.items() if n < 0]
        if sum(self.splits.values()) == 0:
            problems.append("train + val + test must be > 0 frames")
        if self.seed < 0:
            problems.append(f"seed={self.seed} must be >= 0")
        size = self.image_size
        if len(size) != 2 or min(size) < 8 or size[0] % 2 or size[1] % 2:
            problems.append(f"image_size={size} must be (W, H), both even and >= 8")
        if self.grid_size < 8 or self.frames_per_scene < 1 or self.truncation <= 1:
            problems.append("grid_size >= 8, frames_per_scene >= 1 and truncation > 1 required")
        if problems:
            raise ValueError("invalid synthetic dataset parameters: " + "; ".join(problems))
        _ = frame_setup(self).grid  # a clear error when the frustum does not fit the grid

    @property
    def splits(self) -> dict[str, int]:
        return {s: int(getattr(self, s)) for s in SPLITS}

    def description(self) -> dict:
        """The JSON fields of ``dataset.json`` that must match for a dataset to be reused."""
        out = {k: v for k, v in asdict(self).items() if k not in SPLITS}
        out["image_size"] = list(self.image_size)
        out["splits"] = self.splits
        return {"format": "front3d", "generator": GENERATOR, "version": VERSION, **out}

    def plan(self) -> list[tuple[str, int, int]]:
        """(split, scene index, frame index) of every frame, scenes numbered across splits."""
        frames, scene = [], 0
        for split, count in self.splits.items():
            for first in range(0, count, self.frames_per_scene):
                size = min(self.frames_per_scene, count - first)
                frames += [(split, scene, f) for f in range(size)]
                scene += 1
        return frames


def scene_name(index: int) -> str:
    return f"room_{index:05d}"


@lru_cache(maxsize=4)
def frame_setup(params: SyntheticParams) -> FrameSetup:
    """The (cached) camera and grid of a dataset."""
    return FrameSetup(params.image_size, params.grid_size, float(params.voxel_size),
                      params.depth_min, params.depth_max, params.truncation, params.ceiling)


@lru_cache(maxsize=4)
def _scene(params: SyntheticParams, index: int) -> Scene:
    return sample_scene(np.random.default_rng([params.seed, index]), ceiling=params.ceiling)


def write_frame(root: Path, params: SyntheticParams, scene: int, index: int) -> None:
    """Render frame ``index`` of scene ``scene`` and write its six files under ``root``.

    Dtypes as in the 3D-Front files: geometry float64, segmentation int32, weighting int16.
    """
    rng = np.random.default_rng([params.seed, scene, index])
    frame = render_frame(_scene(params, scene), rng, frame_setup(params))
    paths = frame_paths(root, f"{scene_name(scene)}/{index:04d}")
    paths["rgb"].parent.mkdir(parents=True, exist_ok=True)
    write_rgb(paths["rgb"], frame.rgb)
    write_exr_depth(paths["depth"], frame.depth)
    write_npz(paths["segmap"], data=frame.segmap)
    write_npz(paths["geometry"], data=frame.geometry)
    write_npz(paths["segmentation"], data=frame.segmentation)
    write_npz(paths["weighting"], data=frame.weighting)


def _work(task: tuple[Path, SyntheticParams, int, int]) -> None:
    write_frame(*task)


def _single_threaded() -> None:
    """Pool initializer. A child forked from a process whose OpenMP pool has run (any torch op
    on 2+ threads, e.g. inside ``train.py``) hangs in its first parallel op; with one thread
    torch never enters OpenMP, as in DataLoader workers. Workers are the parallelism here."""
    import torch

    torch.set_num_threads(1)


def _write_frames(out: Path, params: SyntheticParams, workers: int, progress: bool) -> None:
    tasks = [(out, params, s, f) for _, s, f in params.plan()]
    bar = tqdm(total=len(tasks), desc="synthetic rooms", unit="frame", disable=not progress)
    with bar:
        if workers <= 1:
            for task in tasks:
                _work(task)
                bar.update()
            return
        # Fork shares the imported modules; consecutive frames of a scene go to one worker.
        context = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with context.Pool(workers, initializer=_single_threaded) as pool:
            for _ in pool.imap(_work, tasks, chunksize=params.frames_per_scene):
                bar.update()


def _write_dataset(out: Path, params: SyntheticParams, workers: int, progress: bool) -> None:
    _write_frames(out, params, workers, progress)
    plan = params.plan()
    for split in SPLITS:
        lines = [f"{scene_name(s)}/{f:04d}\n" for name, s, f in plan if name == split]
        (out / f"{split}_list.txt").write_text("".join(lines))
    setup = frame_setup(params)
    write_npz(out / "frustum_mask.npz", mask=setup.frustum)
    info = {
        **params.description(),
        "intrinsic": setup.intrinsics.matrix().tolist(),
        "lifting_size": [params.image_size[0] // 2, params.image_size[1] // 2],
        "scenes": len({s for _, s, _ in plan}),
        "weighting": WEIGHTING_RULE,
    }
    (out / "dataset.json").write_text(json.dumps(info, indent=2) + "\n")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale(root: Path) -> None:
    """Delete leftovers of interrupted runs (``.<name>.partial-<pid>-*`` of dead processes)."""
    for path in root.parent.glob(f".{root.name}.*-*-*"):
        kind, _, rest = path.name[len(root.name) + 2 :].partition("-")
        pid = rest.partition("-")[0]
        if kind in {"partial", "old"} and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)


def read_info(root: Path) -> dict | None:
    """``dataset.json`` of a synthetic dataset at ``root``, or None when there is none."""
    path = root / "dataset.json"
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return info if isinstance(info, dict) and info.get("generator") == GENERATOR else None


def generate_synthetic(root: str | os.PathLike, *, workers: int = 1, progress: bool = True,
                       **params) -> Path:
    """Generate the benchmark at ``root`` (replacing an older synthetic dataset there).

    Args:
        root: dataset folder; must be absent, empty or hold a dataset of this generator.
        workers: processes (1 = in this process); the output does not depend on it.
        progress: show a tqdm progress bar.
        **params: fields of ``SyntheticParams``.

    Raises:
        FileExistsError: ``root`` holds something that is not a synthetic dataset.
        ValueError / TypeError: invalid or unknown parameters.
    """
    spec = SyntheticParams(**params)
    root = Path(root).absolute()
    if root.exists() and read_info(root) is None and (not root.is_dir() or any(root.iterdir())):
        raise FileExistsError(f"{root}: exists and is not a {GENERATOR} dataset; not replacing it")
    root.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(root)
    tag = f"{os.getpid()}-"
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-{tag}", dir=root.parent))
    try:
        _write_dataset(tmp, spec, workers, progress)
        old = None
        if root.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{root.name}.old-{tag}", dir=root.parent))
            os.replace(root, old / "dataset")
        os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return root


def ensure_synthetic(root: str | os.PathLike, *, workers: int = 1, progress: bool = True,
                     **params) -> Path:
    """``root`` if it holds the benchmark with these parameters, else generate it there first.

    Same arguments as ``generate_synthetic``; returns at once when ``dataset.json`` matches.
    """
    spec = SyntheticParams(**params)
    info = read_info(Path(root))
    if info is not None and all(info.get(k) == v for k, v in spec.description().items()):
        return Path(root).absolute()
    return generate_synthetic(root, workers=workers, progress=progress, **params)
