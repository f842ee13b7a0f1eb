"""What a training run does with ``data.root`` under ``data=synthetic``: never lose a dataset.

* an existing dataset whose ``dataset.json`` matches ``data.synthetic`` is used as it is;
* one that differs is refused, with every difference and the overrides that use it as it is;
* a root that does not exist is generated only when it is the default root (first use);
  another one is a mistyped path or a dataset not generated yet, so it is an error;
* regeneration (replacing a synthetic dataset, never anything else) only on request
  (``data.synthetic.regenerate=true``).

``python -m buol.data.synthetic --root DIR`` (the CLI) is an explicit request for DIR and keeps
its own rule: it generates DIR, replacing an older synthetic dataset there.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from buol.data.io import DataError
from buol.data.synthetic.generate import (
    GENERATOR,
    SyntheticParams,
    _generate,
    _remove_stale,
    generation_lock,
)

# dataset.json key -> the override that sets it (keys in data.* are interpolated into
# data.synthetic; those absent from conf/data/synthetic.yaml need Hydra's "+").
_OVERRIDES = {
    "image_size": "data.image_size", "grid_size": "data.grid_size",
    "voxel_size": "data.voxel_size", "depth_min": "data.depth_min",
    "depth_max": "data.depth_max", "seed": "data.synthetic.seed",
    "frames_per_scene": "+data.synthetic.frames_per_scene",
    "truncation": "+data.synthetic.truncation", "ceiling": "+data.synthetic.ceiling",
    "wall_thickness": "+data.synthetic.wall_thickness", "colours": "+data.synthetic.colours",
}  # fmt: skip


class DatasetMismatch(ValueError):
    """An existing dataset differs from the configuration; nothing was changed."""


def read_description(root: Path) -> dict:
    """``<root>/dataset.json`` of a synthetic dataset; one clear error when it is missing,
    unreadable (e.g. truncated) or written by something else."""
    path = root / "dataset.json"
    if not path.is_file():
        raise DataError(
            root, f"exists but holds no dataset.json, so it is not a {GENERATOR} dataset; "
            "for a dataset in the 3D-Front layout use data=front3d, or pick another data.root",
        )  # fmt: skip
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(
            path, f"cannot be read ({err}): truncated or not JSON, so the dataset may be "
            "incomplete; restore the file or regenerate with data.synthetic.regenerate=true",
        ) from err  # fmt: skip
    if not isinstance(info, dict) or info.get("generator") != GENERATOR:
        raise DataError(path, f"was not written by {GENERATOR}; use data=front3d for this root")
    return info


def differences(info: dict, spec: SyntheticParams) -> list[tuple[str, object, object]]:
    """(key, value in dataset.json, value of the config) of every mismatching field."""
    out = []
    for key, want in spec.description().items():
        have = info.get(key)
        if key == "splits" and isinstance(have, dict):
            out += [(s, have.get(s), n) for s, n in want.items() if have.get(s) != n]
        elif have != want:
            out.append((key, have, want))
    return out


def _mismatch_message(root: Path, diffs: list[tuple[str, object, object]]) -> str:
    listed = "; ".join(f"{key}: {have} there, {want} in the config" for key, have, want in diffs)
    fixable = [(k, h) for k, h, _ in diffs if k in _OVERRIDES or k in ("train", "val", "test")]
    use = " ".join(
        f"{_OVERRIDES.get(k, f'data.synthetic.{k}')}={json.dumps(h, separators=(',', ':'))}"
        for k, h in fixable
    )
    hint = f"To train on it as it is, pass {use}; to" if len(fixable) == len(diffs) else "To"
    return (
        f"{root}: the dataset there does not match data.synthetic ({listed}). It was left as it "
        f"is. {hint} replace it, pass data.synthetic.regenerate=true."
    )


def prepare_root(
    root: str | os.PathLike,
    *,
    regenerate: bool = False,
    default_root: str | os.PathLike | None = None,
    workers: int = 1,
    progress: bool = True,
    **params,
) -> Path:
    """Make sure ``root`` holds the synthetic dataset of ``params`` without losing any data.

    Args:
        root: ``data.root``.
        regenerate: generate ``root`` anew (it may hold an older synthetic dataset, nothing else).
        default_root: the one root that is generated when absent (first use).
        workers, progress: as ``generate_synthetic``.
        **params: ``SyntheticParams`` fields.

    Raises:
        FileNotFoundError: ``root`` does not exist and is not ``default_root``.
        DatasetMismatch: ``root`` holds a synthetic dataset with other parameters.
        DataError: ``root`` holds something else, or an unreadable ``dataset.json``.
    """
    spec = SyntheticParams(**params)
    root = Path(root).absolute()
    is_default = default_root is not None and Path(default_root).absolute() == root
    if regenerate:
        return _locked_generate(root, spec, workers, progress, replace=True)
    if not _present(root):
        if not is_default:
            raise FileNotFoundError(
                f"data.root={root} does not exist (only the default root "
                f"{default_root} is generated on first use): check the path, generate it with "
                f"`python -m buol.data.synthetic --root {root} ...`, or pass "
                "data.synthetic.regenerate=true to generate it here"
            )
        return _locked_generate(root, spec, workers, progress, replace=False)
    diffs = differences(read_description(root), spec)
    if diffs:
        raise DatasetMismatch(_mismatch_message(root, diffs))
    _remove_stale(root)  # .partial-* / .old-* leftovers of crashed runs
    return root


def _present(root: Path) -> bool:
    return root.exists() and (not root.is_dir() or any(root.iterdir()))


def _locked_generate(root: Path, spec, workers: int, progress: bool, replace: bool) -> Path:
    with generation_lock(root):
        if not replace and _present(root):  # another run generated it while we waited
            diffs = differences(read_description(root), spec)
            if diffs:
                raise DatasetMismatch(_mismatch_message(root, diffs))
            return root
        return _generate(root, spec, workers, progress)
