"""Finished jobs of one or more sweep folders: test metrics per row and seed, 2D scores per seed."""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import OmegaConf


def as_list(sweeps: Path | list[Path]) -> list[Path]:
    """One sweep folder or several, as a list."""
    return [sweeps] if isinstance(sweeps, Path) else list(sweeps)


def _jobs(sweeps: list[Path], name: str) -> list[Path]:
    """``<sweep>/<job>/<name>`` of every sweep, in order."""
    return [path for sweep in sweeps for path in sorted(sweep.glob(f"*/{name}"))]


def collect(sweeps: Path | list[Path]) -> dict[str, dict[int, dict[str, float]]]:
    """row -> seed -> test metrics (without the ``test/`` prefix) of every finished job."""
    sweeps = as_list(sweeps)
    runs: dict[str, dict[int, dict[str, float]]] = {}
    seen: dict[tuple[str, int], Path] = {}
    for cfg_path in _jobs(sweeps, ".hydra/config.yaml"):
        job = cfg_path.parent.parent
        metrics_path = job / "test_metrics.json"
        if not metrics_path.is_file():
            continue  # unfinished or failed job: reported as missing, never as a number
        cfg = OmegaConf.load(cfg_path)
        row = cfg.get("row_name") or cfg.model.name
        seed = int(cfg.seed)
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


def collect_2d(sweeps: Path | list[Path]) -> dict[int, dict[str, float]]:
    """seed -> the last validation scores of that seed's 2D model (``val_metrics_2d.json``,
    linked into every job folder from the 2D cache; the first job found per seed)."""
    sweeps = as_list(sweeps)
    out: dict[int, dict[str, float]] = {}
    for scores in _jobs(sweeps, "val_metrics_2d.json"):
        seed = int(OmegaConf.load(scores.parent / ".hydra" / "config.yaml").seed)
        values = json.loads(scores.read_text())
        if values and seed not in out:
            out[seed] = {k.removeprefix("val/"): float(v) for k, v in values.items()}
    return out
