# @package _global_
# What the trained 2D model's depth costs BU and BUOL (the diagnosis of BUOL < BU): the
# ablation's rows bu and buol again, lifting the same cached 2D model's semantics and centers at
# the ground-truth depth and multi-plane occupancy. Same 2D key, data, budget and seeds as the
# ablation sweep (its 2D stage and 10 epochs are pinned here too, so the cache hands both sweeps the
# same 2D model), so each row pairs with that sweep's bu / buol of its seed. Its results with the
# 4-epoch 2D stage are in ablations/results/epochs4/geometry, the 12 cm ones (8-epoch 2D) in
# ablations/results/voxel12/geometry.
#   python -m ablations.run --jobs 2 +sweep=geometry      (report in ablations/results/geometry)
defaults:
  - override /logger: default
  - override /model/stage2d: wide_depth_si  # the ablation's 2D stage
sweep_name: geometry
budget:
  stage2d:
    max_epochs: 10
    check_val_every_n_epoch: 1
  stage3d:
    max_epochs: 2
    limit_train_batches: null
    limit_test_batches: 13
    check_val_every_n_epoch: 1000
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      seed: 0,1,2
      +row: bu_gtgeom,buol_gtgeom
