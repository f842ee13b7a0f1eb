# @package _global_
# The semantic prior's A/B: BU and BUOL on ground-truth 2D (model.stage3d.oracle2d:
# the lifting reads the GT depth, semantics, instances and multi-plane occupancy), with and
# without the prior, at the ablation sweep's 3D budget. The 2D model is only built, not used;
# it comes from the same per-seed cache as the ablation (whose config this one builds on: its 2D stage
# and budget, 10 epochs; 4 when its results were measured, which the ground-truth 2D leaves unchanged).
#   python -m ablations.run +sweep=prior      (report in ablations/results/prior)
defaults:
  - ablation  # its logger, 2D stage and 2D budget: one cached 2D model per seed for both
  - _self_
sweep_name: prior
# Its committed results were measured on the dense 3D backend (the default then).
model:
  stage3d:
    model:
      backend: dense
budget:
  stage3d:
    max_epochs: 1
    limit_train_batches: 75
    limit_test_batches: 13
    check_val_every_n_epoch: 1000
hydra:
  sweeper:
    params:
      seed: 0,1
      +row: bu_gt2d,bu_gt2d_noprior,buol_gt2d,buol_gt2d_noprior
