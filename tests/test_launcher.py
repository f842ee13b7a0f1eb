"""Sweeps through hydra-submitit-launcher: the SLURM job script, and the local executor running
the miniature ablation sweep as 2 parallel jobs that share one 2D stage."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import hydra
import pytest
import submitit
from hydra import compose, initialize_config_dir
from prq_checks import assert_consistent_metrics
from test_pipeline import CONF, TINY

from ablations.report import main as report_main

ROOT = Path(__file__).resolve().parents[1]


class Submitted(Exception):
    """Raised instead of submitting: carries the sbatch script submitit would have sent."""


def sbatch_script(monkeypatch, tmp_path, *overrides: str) -> str:
    """The job script of ``hydra/launcher=slurm`` for one job, without a cluster."""
    fake = tmp_path / "bin"
    fake.mkdir(exist_ok=True)
    (fake / "srun").write_text("#!/bin/sh\nexit 1\n")  # submitit only checks that it exists
    (fake / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake}{os.pathsep}{os.environ['PATH']}")

    def capture(executor, fn, *args):
        raise Submitted(executor._executor._make_submission_file_text("python job.py", "uid"))

    monkeypatch.setattr(submitit.AutoExecutor, "map_array", capture)
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("train", overrides=["hydra/launcher=slurm", f"hydra.sweep.dir={tmp_path}",
                                          *overrides], return_hydra_config=True)  # fmt: skip
    launcher = hydra.utils.instantiate(cfg.hydra.launcher)
    launcher.setup(hydra_context=None, task_function=None, config=cfg)
    with pytest.raises(Submitted) as job:
        launcher.launch([["seed=0"]], initial_job_idx=0)
    return str(job.value)


def test_slurm_job_asks_for_one_gpu_and_the_clusters_settings(monkeypatch, tmp_path):
    script = sbatch_script(monkeypatch, tmp_path, "hydra.launcher.partition=gpu_a100",
                           "hydra.launcher.account=proj42", "hydra.launcher.timeout_min=90",
                           "hydra.launcher.mem_gb=64")  # fmt: skip
    for line in ("--partition=gpu_a100", "--account=proj42", "--time=90", "--mem=64GB",
                 "--gpus-per-node=1", "--ntasks-per-node=1", "--nodes=1"):  # fmt: skip
        assert f"#SBATCH {line}\n" in script, line


def test_slurm_settings_come_from_the_git_ignored_local_file(monkeypatch, tmp_path):
    if (CONF / "local" / "slurm.yaml").is_file():
        pytest.skip("this checkout has its own conf/local/slurm.yaml, which takes precedence")
    local = tmp_path / "extra" / "local"
    local.mkdir(parents=True)
    example = (CONF / "local" / "slurm.example.yaml").read_text()
    (local / "slurm.yaml").write_text(example.replace("my_project", "from_local_file"))
    script = sbatch_script(monkeypatch, tmp_path, f"hydra.searchpath=[file://{local.parent}]")
    assert "#SBATCH --account=from_local_file\n" in script
    assert "#SBATCH --partition=gpu\n" in script
    assert "--account" not in sbatch_script(monkeypatch, tmp_path)  # no file, no account
    ignored = subprocess.run(["git", "check-ignore", "-q", "conf/local/slurm.yaml"], cwd=ROOT)
    assert ignored.returncode == 0  # a user's cluster settings are never committed


def test_miniature_sweep_runs_as_parallel_jobs_sharing_one_2d_stage(tmp_path):
    """bu and buol (same seed, so the same 2D model) as two submitit jobs started together.

    Not a fast_dev_run (which bypasses the 2D cache): one batch per stage instead.
    """
    sweep, data = tmp_path / "sweep", tmp_path / "data"
    common = [*TINY, f"paths.root_dir={tmp_path}", f"data.root={data}",
              f"data.synthetic.default_root={data}",
              "trainer.limit_train_batches=1", "trainer.limit_val_batches=1",
              "trainer.limit_test_batches=1", "budget.stage2d.max_epochs=1",
              "budget.stage2d.check_val_every_n_epoch=1"]  # fmt: skip
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        hydra.utils.instantiate(compose("train", overrides=common).data).prepare_data()
    command = [sys.executable, "train.py", "-m", "--config-dir", "ablations/conf",
               "+sweep=ablation", "hydra/launcher=local", "seed=0", "+row=bu,buol",
               f"hydra.sweep.dir={sweep}",
               "budget.stage3d.limit_train_batches=1", "budget.stage3d.limit_test_batches=1",
               "logger=csv", *common]  # fmt: skip
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    jobs = sorted(p.parent.parent for p in sweep.glob("*/.hydra/config.yaml"))
    assert [p.name.split("_", 1)[1] for p in jobs] == ["bu_seed0", "buol_seed0"]

    # Parallel: each job started before the other one finished (job logs are per process).
    spans = [((j / ".hydra" / "config.yaml").stat().st_mtime,
              (j / "test_metrics.json").stat().st_mtime) for j in jobs]  # fmt: skip
    assert spans[0][0] < spans[1][1] and spans[1][0] < spans[0][1], spans
    assert len(list(sweep.glob(".submitit/*/*_result.pkl"))) == 2

    # One 2D stage between them: one job trained and published it, the other waited and reused.
    logs = [(j / "train.log").read_text() for j in jobs]
    assert sum("reusing cached 2D checkpoint" in text for text in logs) == 1, logs
    assert len(list((tmp_path / "cache" / "stage2d").glob("*/model2d.ckpt"))) == 1
    assert sum((j / "checkpoints_2d").is_dir() for j in jobs) == 1  # the 2D fit ran once

    # The report of the miniature ablation reads both rows.
    out = tmp_path / "results"
    assert report_main(["--sweep", str(sweep), "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert sorted(r["row"] for r in rows) == ["bu", "buol"]
    for job in jobs:
        assert_consistent_metrics(job / "test_metrics.json")
    logged = {j.name.split("_", 1)[1]: json.loads((j / "test_metrics.json").read_text())
              for j in jobs}  # fmt: skip
    for r in rows:  # the report's PRQ is the run's logged one
        assert abs(float(r["prq"]) - logged[f"{r['row']}_seed0"]["test/prq"]) < 1e-3, r
