"""A miniature ablation sweep (2 variants, tiny data, fast_dev_run) through the report command."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

from prq_checks import assert_consistent_metrics, predicted_segments
from test_pipeline import TINY

from ablations.report import main as report_main

ROOT = Path(__file__).resolve().parents[1]


def run_tiny_sweep(tmp_path: Path, rows: list[str], ckpt_2d: Path, *extra: str) -> Path:
    """The ablation sweep's ``rows`` at seed 0 on tiny data (fast_dev_run), every 3D stage from
    ``ckpt_2d``; returns the sweep folder."""
    sweep = tmp_path / "sweep"
    command = [
        sys.executable, "train.py", "-m", "--config-dir", "ablations/conf", "+sweep=ablation",
        "seed=0", f"+row={','.join(rows)}", f"hydra.sweep.dir={sweep}", *TINY,
        f"paths.root_dir={tmp_path}", f"data.root={tmp_path}/data", "trainer.fast_dev_run=true",
        f"data.synthetic.default_root={tmp_path}/data", *extra, f"ckpt_2d={ckpt_2d}",
    ]  # fmt: skip
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return sweep


def test_miniature_sweep_end_to_end(tmp_path, lifting_2d):
    """Both rows start from conftest's ``lifting_2d`` so that BUOL's row lifts voxels."""
    sweep = run_tiny_sweep(tmp_path, ["bu", "buol"], lifting_2d)
    logged = {p.parent.name.split("_", 1)[1]: json.loads(p.read_text())
              for p in sweep.glob("*/test_metrics.json")}  # fmt: skip
    assert sorted(logged) == ["bu_seed0", "buol_seed0"]
    for values in logged.values():
        assert_consistent_metrics(values)
    assert predicted_segments(logged["buol_seed0"]) > 0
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
    for r in rows:  # the report's PRQ is the run's logged one
        assert abs(float(r["prq"]) - logged[f"{r['row']}_seed0"]["test/prq"]) < 1e-3, r
    assert (out / "prq_by_category_buol.png").stat().st_size > 1000
    assert (out / "prq_by_category.png").is_file()


def test_orderings_compare_rows_seed_by_seed():
    """A large seed spread shared by both rows (the 2D model) does not hide a consistent gap."""
    from ablations.report import orderings, paired_gaps

    runs = {
        "buol": {0: {"prq": 14.0}, 1: {"prq": 9.0}},
        "bu": {0: {"prq": 13.0}, 1: {"prq": 8.5}},
        "td_pd_random": {0: {"prq": 15.0}, 1: {"prq": 8.0}},
        "bu_3d": {0: {"prq": 12.0}},
    }
    assert paired_gaps(runs["buol"], runs["bu"]) == {0: 1.0, 1: 0.5}
    assert paired_gaps(runs["bu"], runs["bu_3d"]) == {0: 1.0}  # seed 1 missing in bu_3d
    lines = {line.split(":")[0][2:]: line for line in orderings(runs)}
    helps = lines["occupancy-aware lifting helps (BUOL > BU)"]
    assert "**holds in both seeds**" in helps and "paired gap +0.75" in helps
    assert "seed 0: +1.00, seed 1: +0.50" in helps
    assert "**mixed" in lines["bottom-up beats top-down (BU > TD-PD)"]
    assert "**holds**" in lines["2D centers group better than 3D centers (BU > BU-3D)"]
    assert "not measured (missing runs)" in lines["category-sorted beats random instance channels"]


def _finished_job(job: Path, row: str, seed: int, prq: float) -> None:
    """A job folder as a finished sweep job leaves it: its config and its test metrics."""
    (job / ".hydra").mkdir(parents=True)
    config = f"row_name: {row}\nseed: {seed}\nmodel: {{name: x}}\n"
    (job / ".hydra" / "config.yaml").write_text(config)
    metrics = {f"test/{k}": prq for k in ("prq", "rsq", "rrq", "prq_th", "prq_st")}
    (job / "test_metrics.json").write_text(json.dumps(metrics))


def test_sweeps_run_apart_are_merged_and_an_overlap_is_refused(tmp_path):
    """One sweep per seed (side by side or on two machines) gives one report over all seeds."""
    import pytest

    from ablations.report import collect

    for seed, (bu, buol) in enumerate([(20.0, 22.0), (18.0, 21.0)]):
        _finished_job(tmp_path / f"seed{seed}" / "0_bu", "bu", seed, bu)
        _finished_job(tmp_path / f"seed{seed}" / "1_buol", "buol", seed, buol)
    _finished_job(tmp_path / "geometry" / "0_bu_gtgeom", "bu_gtgeom", 0, 25.0)
    out = tmp_path / "out"
    sweeps = [str(tmp_path / "seed0"), str(tmp_path / "seed1"), str(tmp_path / "geometry")]
    assert report_main(["--sweep", *sweeps, "--out", str(out)]) == 0
    tables = (out / "tables.md").read_text()
    assert "Seeds: [0, 1]" in tables
    assert "seed 0: +2.00, seed 1: +3.00" in tables
    # the geometry diagnostic pairs its row with the ablation sweep's row of the same seed
    assert "## Trained 2D semantics on ground-truth geometry" in tables
    helps = next(x for x in tables.splitlines() if "ground-truth geometry helps BU:" in x)
    assert "seed 0: +5.00" in helps
    assert "semantic prior on ground-truth 2D" not in tables
    _finished_job(tmp_path / "again" / "0_bu", "bu", 1, 30.0)
    with pytest.raises(ValueError, match="row 'bu' seed 1 finished twice: .*seed1/0_bu"):
        collect([tmp_path / "seed1", tmp_path / "again"])


def test_prior_sweep_report_has_only_the_prior_section(tmp_path):
    """A sweep of the prior A/B rows renders its own table and paired comparisons."""
    from ablations.report import render

    values = {
        "bu_gt2d": (60.0, 58.0),
        "bu_gt2d_noprior": (55.0, 57.0),
        "buol_gt2d": (66.0, 62.0),
        "buol_gt2d_noprior": (61.0, 63.0),
    }
    for n, (row, prqs) in enumerate(values.items()):
        for seed, prq in enumerate(prqs):
            _finished_job(tmp_path / "sweep" / f"{n}_{seed}", row, seed, prq)
    tables = render(tmp_path / "sweep", tmp_path / "out")
    assert "## The semantic prior on ground-truth 2D" in tables
    assert "Table 4" not in tables and "ground-truth geometry" not in tables
    lines = tables.splitlines()
    bu = next(x for x in lines if "the prior helps BU (GT 2D)" in x)
    assert "**holds in both seeds**" in bu and "seed 0: +5.00, seed 1: +1.00" in bu
    buol = next(x for x in lines if "the prior helps BUOL (GT 2D)" in x)
    assert "**mixed" in buol and "seed 0: +5.00, seed 1: -1.00" in buol
    assert "| BUOL, GT 2D, prior | 64.00 ± 2.83" in tables


def test_2d_scores_are_reported_per_seed(tmp_path):
    from ablations.report import collect_2d, stage2d_table

    for seed, chair in ((0, 61.25), (1, 48.0)):
        for job in (f"a{seed}", f"b{seed}"):
            folder = tmp_path / job
            (folder / ".hydra").mkdir(parents=True)
            (folder / ".hydra" / "config.yaml").write_text(f"seed: {seed}\n")
            scores = {"val/miou_th": chair / 2, "val/iou/chair": chair}
            (folder / "val_metrics_2d.json").write_text(json.dumps(scores))
    scores = collect_2d(tmp_path)
    assert scores == {
        0: {"miou_th": 30.625, "iou/chair": 61.25},
        1: {"miou_th": 24.0, "iou/chair": 48.0},
    }
    lines = stage2d_table(scores)
    assert lines[0] == "| 2D val | seed 0 | seed 1 |"
    assert "| chair | 61.2 | 48.0 |" in lines and "| bed | – | – |" in lines


def test_make_ablations_writes_its_sweep_under_buol_root(tmp_path, monkeypatch):
    """Like every run's outputs, the sweep folder follows BUOL_ROOT (it used to stay in the
    repository); RUN.md names it."""
    import ablations.run as run

    seen = {}

    def fake_pool(name, overrides, sweep, jobs):
        seen["sweep"] = sweep
        return [], "a fake pool"

    def fake_render(sweep, out):
        out.mkdir(parents=True)

    monkeypatch.setattr(run, "ROOT", tmp_path / "repo")
    monkeypatch.setattr(run, "_pool", fake_pool)
    monkeypatch.setattr(run, "render", fake_render)
    monkeypatch.setenv("BUOL_ROOT", str(tmp_path / "root"))
    assert run.main(["--jobs", "1"]) == 0
    assert seen["sweep"].parent == (tmp_path / "root" / "outputs" / "ablation").resolve()
    assert seen["sweep"].is_dir()
    notes = (tmp_path / "repo" / "ablations" / "results" / "RUN.md").read_text()
    assert f"sweep folder: `{seen['sweep']}`" in notes
