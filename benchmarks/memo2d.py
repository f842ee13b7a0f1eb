"""The frozen 2D outputs kept across the 3D epochs, against recomputing them every epoch.

Usage: ``python benchmarks/memo2d.py ckpt_2d=PATH [--out DIR] [override ...]`` (overrides as for
``train.py --config-dir ablations/conf +sweep=ablation``; default ``seed=0 +row=bu``).

Trains the same row twice, side by side, one thread each: ``model.stage3d.outputs2d_memory_gb=0``
(the 2D model runs on every batch) and the default budget (the first epoch keeps the outputs, the
later ones reuse them). Both arms do the same work in epoch 1, so its ratio shows how evenly the
two cores ran; the ratio of the later epochs is the saving. Prints each arm's training-epoch wall
times (``time/train_epoch_s``) and test PRQ, and whether the two test results are identical.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the ablations package at the root

from ablations.pool import Task, run_pool  # noqa: E402

ARMS = {"recompute": "model.stage3d.outputs2d_memory_gb=0", "memo": None}


def epoch_seconds(run_dir: Path) -> list[float]:
    """The ``time/train_epoch_s`` values of the 3D stage's CSV log, in epoch order."""
    rows = []
    for path in sorted(run_dir.glob("csv_3d/*/metrics.csv")):
        with path.open() as f:
            rows += [float(r["time/train_epoch_s"]) for r in csv.DictReader(f)
                     if r.get("time/train_epoch_s")]  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None,
                        help="run folders (default: a new temp dir; an arm already done there "
                             "is not run again)")  # fmt: skip
    args, overrides = parser.parse_known_args()
    if not any(o.startswith("ckpt_2d=") for o in overrides):
        parser.error("ckpt_2d=PATH (a Stage2D checkpoint, e.g. a sweep's 2d_seed0/model2d.ckpt)")
    defaults = [o for o in ("seed=0", "+row=bu") if o.split("=")[0] not in
                {x.split("=")[0] for x in overrides}]  # fmt: skip
    out = args.out or Path(tempfile.mkdtemp(prefix="buol-memo2d-"))
    tasks = [Task(arm, ["+sweep=ablation", *defaults, *overrides, *([extra] if extra else [])])
             for arm, extra in ARMS.items()]  # fmt: skip
    # the sweep's own pool: one process per arm, one thread each, <out>/<arm>/process.log
    if run_pool(tasks, out, jobs=2, threads=1):
        sys.exit(f"an arm failed: see {out}/*/process.log")
    tests = {arm: json.loads((out / arm / "test_metrics.json").read_text()) for arm in ARMS}
    times = {arm: epoch_seconds(out / arm) for arm in ARMS}
    print(f"run folders: {out}")
    print("| arm | " + " | ".join(f"epoch {e + 1} (s)" for e in range(len(times["memo"])))
          + " | test PRQ |")  # fmt: skip
    for arm in ARMS:
        cells = " | ".join(f"{t:.1f}" for t in times[arm])
        print(f"| {arm} | {cells} | {tests[arm]['test/prq']:.2f} |")
    ratios = [m / r for m, r in zip(times["memo"], times["recompute"], strict=True)]
    print("memo / recompute per epoch: " + ", ".join(f"{x:.3f}" for x in ratios))
    print("test metrics identical:", tests["memo"] == tests["recompute"])


if __name__ == "__main__":
    main()
