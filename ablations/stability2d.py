"""How stable the 2D stage is: val thing mIoU and depth error per epoch, over seeds and precisions.

    python -m ablations.stability2d --seeds 0,1,2,3,4 --precisions 32-true,bf16-mixed --jobs 2
    python -m ablations.stability2d --collect outputs/ablation/<time>   # the sweep's 2D runs

The first form trains the ablation sweep's 2D stage (``+sweep=ablation``, so the same data,
budget and loss as every row of ``make ablations``) once per (seed, precision), without the
2D cache so that every run logs its own epochs, as a local pool (``ablations.pool``) into
``outputs/stability2d/<time>/2d_seed<S>_<precision>`` (under ``BUOL_ROOT`` when it is set);
extra arguments are Hydra overrides for every run. Both forms then print the table (Markdown)
of every folder holding a 2D run's ``csv_2d/version_0/metrics.csv``, with per precision the
lowest thing mIoU and the spread between seeds, against the targets (every seed at least
``--target`` %, a spread of at most ``--spread`` points).
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Run2D:
    """The val metrics of one 2D run, per validated epoch (epoch numbers from 1)."""

    folder: Path
    seed: int
    precision: str
    epochs: tuple[int, ...]
    thing_miou: tuple[float, ...]  # %
    depth_error: tuple[float, ...]  # metres
    zero_things: tuple[str, ...]  # thing classes at 0 % IoU at the last epoch


def _precision(folder: Path) -> str:
    """The run's resolved ``trainer.precision``, from the config tree it writes (the saved
    Hydra config holds the unresolved ``${buol.precision:}``)."""
    tree = folder / "config_tree.log"
    text = tree.read_text() if tree.is_file() else ""
    match = re.search(r"^[^\n]*\bprecision: (\S+)", text, re.MULTILINE)
    return match.group(1) if match else "?"


def _seed(folder: Path) -> int:
    """The run's top-level ``seed`` (``.hydra/config.yaml``), -1 when not found."""
    path = folder / ".hydra" / "config.yaml"
    match = re.search(r"^seed: (-?\d+)$", path.read_text() if path.is_file() else "", re.MULTILINE)
    return int(match.group(1)) if match else -1


def read_run(folder: Path, things: tuple[str, ...]) -> Run2D:
    """The per-epoch val metrics of the 2D run in ``folder``.

    Raises:
        FileNotFoundError: no ``csv_2d/version_0/metrics.csv`` in ``folder``.
        ValueError: the file holds no validation row.
    """
    path = folder / "csv_2d" / "version_0" / "metrics.csv"
    with path.open(newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("val/miou_th")]
    if not rows:
        raise ValueError(f"{path}: no validation row (val/miou_th)")
    last = rows[-1]
    zero = tuple(c for c in things if float(last.get(f"val/iou/{c}") or "nan") == 0.0)
    return Run2D(
        folder=folder,
        seed=_seed(folder),
        precision=_precision(folder),
        epochs=tuple(int(r["epoch"]) + 1 for r in rows),
        thing_miou=tuple(float(r["val/miou_th"]) for r in rows),
        depth_error=tuple(float(r["val/depth_abs_m"]) for r in rows),
        zero_things=zero,
    )


def find_runs(roots: list[Path], things: tuple[str, ...]) -> list[Run2D]:
    """Every 2D run under ``roots`` (folders holding ``csv_2d``) that has validated an epoch,
    by precision then seed; a run still in its first epoch (no log or no validation row yet)
    is left out with a line on stderr, so that a sweep in progress can be tabulated."""
    folders = sorted({p.parent for r in roots for p in r.rglob("csv_2d")})
    runs = []
    for folder in folders:
        try:
            runs.append(read_run(folder, things))
        except (FileNotFoundError, ValueError) as err:
            print(f"left out (no validated epoch yet?): {err}", file=sys.stderr)
    return sorted(runs, key=lambda r: (r.precision, r.seed, str(r.folder)))


def table(runs: list[Run2D], target: float = 75.0, spread: float = 5.0) -> str:
    """Markdown: one line per run (a column per validated epoch), then per precision the lowest
    final thing mIoU and the spread between runs."""
    epochs = sorted({e for r in runs for e in r.epochs})
    head = ["precision", "seed", *(f"thing mIoU e{e}" for e in epochs),
            *(f"depth e{e} (m)" for e in epochs), "things at 0 %"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in runs:
        miou, depth = dict(zip(r.epochs, r.thing_miou)), dict(zip(r.epochs, r.depth_error))
        cells = [r.precision, str(r.seed),
                 *(f"{miou[e]:.1f}" if e in miou else "" for e in epochs),
                 *(f"{depth[e]:.3f}" if e in depth else "" for e in epochs),
                 ", ".join(r.zero_things) or "none"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    for precision in sorted({r.precision for r in runs}):
        chosen = [r for r in runs if r.precision == precision]
        final = [r.thing_miou[-1] for r in chosen]
        low, width = min(final), max(final) - min(final)
        seeds = ", ".join(str(s) for s in sorted({r.seed for r in chosen}))
        verdict = "met" if low >= target and width <= spread else "not met"
        lines.append(
            f"- {precision}, {len(chosen)} run(s), seeds {seeds}: final thing mIoU "
            f"{low:.1f}-{max(final):.1f} %, spread {width:.1f} points; target (every run >= "
            f"{target:g} %, spread <= {spread:g}): {verdict}"
        )
    return "\n".join(lines)


def train(seeds: list[str], precisions: list[str], jobs: int, overrides: list[str]) -> Path:
    """Train one 2D stage per (seed, precision) as a local pool; returns the sweep folder."""
    from ablations.pool import Task, run_pool, sweep_folder, threads_per_job

    sweep = sweep_folder("stability2d", ROOT)
    sweep.mkdir(parents=True)
    common = ["+sweep=ablation", "+row=buol", "stage=2d", "cache_2d=false", *overrides]
    tasks = [Task(f"2d_seed{s}_{p}", [*common, f"seed={s}", f"trainer.precision={p}"],
                  done_file="model2d.ckpt") for p in precisions for s in seeds]  # fmt: skip
    threads = threads_per_job(jobs)
    failed = run_pool(tasks, sweep, jobs=jobs, threads=threads)
    if failed:
        print(f"failed (logs: <folder>/process.log under {sweep}): {', '.join(failed)}")
    return sweep


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--collect", type=Path, nargs="+", help="tabulate existing 2D runs")
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--precisions", default="32-true,bf16-mixed")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--target", type=float, default=75.0, help="lowest thing mIoU, %%")
    parser.add_argument("--spread", type=float, default=5.0, help="largest spread, points")
    args, overrides = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    from buol.classes import class_table

    things = tuple(class_table("front3d").name(c) for c in class_table("front3d").things)
    roots = args.collect or [train(args.seeds.split(","), args.precisions.split(","),
                                   args.jobs, overrides)]  # fmt: skip
    runs = find_runs(roots, things)
    if not runs:
        print(f"no 2D run (csv_2d) under {', '.join(map(str, roots))}")
        return 1
    print(table(runs, args.target, args.spread))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
