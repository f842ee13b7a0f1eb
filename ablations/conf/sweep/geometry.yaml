# @package _global_
# What the trained 2D model's depth costs BU and BUOL (issue 9's diagnosis of BUOL < BU): the
# ablation's rows bu and buol again, lifting the same cached 2D model's semantics and centers at
# the ground-truth depth and multi-plane occupancy. Same 2D key, data, budget and seeds as the
# ablation sweep, so each row pairs with that sweep's bu / buol of its seed.
#   python -m ablations.run +sweep=geometry      (report in ablations/results/geometry)
defaults:
  - override /logger: default
sweep_name: geometry
budget:
  stage2d:
    max_epochs: 8
    check_val_every_n_epoch: 2
  stage3d:
    max_epochs: 1
    limit_train_batches: 75
    limit_test_batches: 13
    check_val_every_n_epoch: 1000
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      seed: 0,1,2
      +row: bu_gtgeom,buol_gtgeom
