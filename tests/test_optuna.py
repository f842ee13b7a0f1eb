"""``hparams_search=optuna``: a 2-trial search of the 3D stage that optimises the validation PRQ."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml
from hydra import compose, initialize_config_dir
from prq_checks import assert_consistent_metrics
from test_pipeline import CONF, TINY

ROOT = Path(__file__).resolve().parents[1]
SEARCHED = {"model.stage3d.optimizer.lr", "model.stage3d.loss.occupancy_weight",
            "model.stage3d.loss.semantic_weight", "model.stage3d.loss.geometry_weight",
            "model.stage3d.loss.offset_weight"}  # fmt: skip


def test_search_optimises_validation_prq_of_the_3d_stage():
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF)):
        cfg = compose("train", overrides=["hparams_search=optuna"], return_hydra_config=True)
    assert cfg.optimized_metric == "val/prq"  # never a test metric
    assert cfg.budget.stage3d.check_val_every_n_epoch == 1  # so validation runs
    assert cfg.hydra.sweeper.direction == "maximize"
    assert set(cfg.hydra.sweeper.params) == SEARCHED
    assert not any(key.startswith("model.stage2d") for key in cfg.hydra.sweeper.params)


def test_two_trials_with_fast_dev_run(tmp_path):
    sweep = tmp_path / "sweep"
    command = [sys.executable, "train.py", "hparams_search=optuna", "hydra.sweeper.n_trials=2",
               f"hydra.sweep.dir={sweep}", *TINY, f"paths.root_dir={tmp_path}",
               f"data.root={tmp_path}/data", "trainer.fast_dev_run=true",
               f"data.synthetic.default_root={tmp_path}/data"]  # fmt: skip
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    result = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    assert set(result["best_params"]) == SEARCHED

    trials = sorted(p.parent.parent for p in sweep.glob("*/.hydra/overrides.yaml"))
    assert len(trials) == 2
    sampled = [yaml.safe_load((t / ".hydra" / "overrides.yaml").read_text()) for t in trials]
    assert sampled[0] != sampled[1]  # two different points of the search space
    # Each trial returned its val/prq (run() raises when the optimized metric was not logged,
    # and a failed trial fails the sweep); the test split was scored but not optimised.
    assert isinstance(result["best_value"], float) and 0.0 <= result["best_value"] <= 100.0
    for trial in trials:
        assert_consistent_metrics(trial / "test_metrics.json")
