# @package _global_
# Hyper-parameter search of the 3D stage with Optuna (hydra-optuna-sweeper >= 1.3.0):
#   python train.py hparams_search=optuna                       # 20 trials, one after another
#   python train.py hparams_search=optuna hydra/launcher=slurm hydra.sweeper.n_jobs=4
# Every trial has the same 2D config, so the 2D stage is trained once and then read from the
# cache. The search maximises the PRQ of the last validation pass of the 3D stage, never a test
# metric; validation therefore runs after every 3D epoch here. The test split is still scored
# (and written to test_metrics.json) but plays no part in the search.
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

optimized_metric: val/prq
sweep_name: optuna
budget:
  stage3d:
    check_val_every_n_epoch: 1
model:
  stage3d:
    loss:  # the searched weights, at their official values (buol.models.losses3d)
      occupancy_weight: 10.0
      semantic_weight: 1.0
      geometry_weight: 1.0
      offset_weight: 0.01

hydra:
  mode: MULTIRUN
  sweep:
    subdir: ${hydra.job.num}
  sweeper:
    direction: maximize
    study_name: buol_stage3d
    storage: null  # in memory; sqlite:///optuna.db keeps the study across restarts
    n_trials: 20
    n_jobs: 1  # trials per batch launched together (parallel with hydra/launcher=local|slurm)
    sampler:
      seed: ${seed}
      n_startup_trials: 8
    params:
      model.stage3d.optimizer.lr: tag(log, interval(1.0e-4, 3.0e-3))
      model.stage3d.loss.occupancy_weight: tag(log, interval(2.0, 40.0))
      model.stage3d.loss.semantic_weight: tag(log, interval(0.3, 3.0))
      model.stage3d.loss.geometry_weight: tag(log, interval(0.3, 3.0))
      model.stage3d.loss.offset_weight: tag(log, interval(1.0e-3, 1.0e-1))
