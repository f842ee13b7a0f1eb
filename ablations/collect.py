"""Finished jobs of one or more sweep folders: test metrics per row and seed, 2D scores per seed.

A job's ``.hydra/config.yaml`` is read as plain yaml (no interpolation resolved, nothing built)
and under the rule of :mod:`buol.config_guard`, since sweep folders are shared: a ``_target_``
that no config file of buol names, or a value naming a callable, is refused (``trust``: read it
anyway). Only ``row_name`` / ``model.name`` (a plain name) and ``seed`` (an integer) are used.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import yaml

from buol.config_guard import ConfigRefused, check_tree

_NAME = re.compile(r"[\w.-]+")


def as_list(sweeps: Path | list[Path]) -> list[Path]:
    """One sweep folder or several, as a list."""
    return [sweeps] if isinstance(sweeps, Path) else list(sweeps)


def _jobs(sweeps: list[Path], name: str) -> list[Path]:
    """``<sweep>/<job>/<name>`` of every sweep, in order."""
    return [path for sweep in sweeps for path in sorted(sweep.glob(f"*/{name}"))]


def job_config(path: Path, trust: bool = False) -> dict[str, Any]:
    """A job's ``.hydra/config.yaml`` as plain data, checked by ``buol.config_guard`` unless
    ``trust``; raises :class:`ConfigRefused` naming the file."""
    try:
        tree = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigRefused(f"{path}: not yaml ({str(err).splitlines()[0]})") from None
    if not isinstance(tree, dict):
        raise ConfigRefused(f"{path}: not a yaml mapping")
    if not trust:
        check_tree(tree, str(path), hint=" (ablations.report --trust-run-config reads it anyway)")
    return tree


def job_seed(tree: dict, path: Path) -> int:
    seed = tree.get("seed")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ConfigRefused(f"{path}: seed={seed!r} is not an integer")
    return seed


def job_row(tree: dict, path: Path) -> str:
    model = tree.get("model")
    row = tree.get("row_name") or (model.get("name") if isinstance(model, dict) else None)
    if not isinstance(row, str) or not _NAME.fullmatch(row):
        raise ConfigRefused(f"{path}: row_name / model.name={row!r} is not a plain name")
    return row


def collect(
    sweeps: Path | list[Path], trust: bool = False
) -> dict[str, dict[int, dict[str, float]]]:
    """row -> seed -> test metrics (without the ``test/`` prefix) of every finished job."""
    sweeps = as_list(sweeps)
    runs: dict[str, dict[int, dict[str, float]]] = {}
    seen: dict[tuple[str, int], Path] = {}
    for cfg_path in _jobs(sweeps, ".hydra/config.yaml"):
        job = cfg_path.parent.parent
        metrics_path = job / "test_metrics.json"
        if not metrics_path.is_file():
            continue  # unfinished or failed job: reported as missing, never as a number
        cfg = job_config(cfg_path, trust)
        row, seed = job_row(cfg, cfg_path), job_seed(cfg, cfg_path)
        if (row, seed) in seen:
            raise ValueError(
                f"row {row!r} seed {seed} finished twice: {seen[row, seed]} and {job}; "
                "pass sweeps that do not overlap"
            )
        seen[row, seed] = job
        metrics = json.loads(metrics_path.read_text())
        runs.setdefault(row, {})[seed] = {
            k.removeprefix("test/"): float(v) for k, v in metrics.items()
        }
    if not runs:
        where = ", ".join(str(s) for s in sweeps)
        raise FileNotFoundError(f"no finished runs (test_metrics.json) under {where}")
    return runs


def collect_2d(sweeps: Path | list[Path], trust: bool = False) -> dict[int, dict[str, float]]:
    """seed -> the last validation scores of that seed's 2D model (``val_metrics_2d.json``,
    linked into every job folder from the 2D cache; the first job found per seed)."""
    sweeps = as_list(sweeps)
    out: dict[int, dict[str, float]] = {}
    for scores in _jobs(sweeps, "val_metrics_2d.json"):
        path = scores.parent / ".hydra" / "config.yaml"
        seed = job_seed(job_config(path, trust), path)
        values = json.loads(scores.read_text())
        if values and seed not in out:
            out[seed] = {k.removeprefix("val/"): float(v) for k, v in values.items()}
    return out
