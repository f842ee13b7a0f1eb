"""A miniature ablation sweep (2 variants, tiny data, fast_dev_run) through the report command."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

from test_pipeline import TINY

from ablations.report import main as report_main

ROOT = Path(__file__).resolve().parents[1]


def test_miniature_sweep_end_to_end(tmp_path):
    sweep = tmp_path / "sweep"
    command = [
        sys.executable, "train.py", "-m", "--config-dir", "ablations/conf", "+sweep=ablation",
        "seed=0", "+row=bu,buol", f"hydra.sweep.dir={sweep}", *TINY,
        f"paths.root_dir={tmp_path}", f"data.root={tmp_path}/data", "trainer.fast_dev_run=true",
    ]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    out = tmp_path / "results"
    assert report_main(["--sweep", str(sweep), "--out", str(out)]) == 0

    tables = (out / "tables.md").read_text()
    assert "## Variants (paper Table 4)" in tables
    bu_row = next(line for line in tables.splitlines() if line.startswith("| BU |"))
    assert "50.76" in bu_row  # the paper's value beside ours
    assert "TD-PD: not measured" not in tables  # orderings with missing rows say so plainly
    assert "not measured (missing runs)" in tables
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert sorted(r["row"] for r in rows) == ["bu", "buol"]
    assert all(0.0 <= float(r["prq"]) <= 100.0 for r in rows)
    assert (out / "prq_by_category_buol.png").stat().st_size > 1000
    assert (out / "prq_by_category.png").is_file()
