# @package _global_
# The geometry diagnostic's rows (bu_gtgeom, buol_gtgeom: trained 2D semantics and centers at the
# ground-truth depth and multi-plane occupancy) with three times the 3D steps (3 epochs of 75
# batches): does BUOL's thin-thing deficit shrink as the 3D stage converges? Same cached 2D key,
# data and test frames as the ablation; seed 0. Not merged with the geometry sweep (same rows,
# another budget): report in ablations/results/convergence.
#   python -m ablations.run --jobs 2 +sweep=convergence
defaults:
  - override /logger: default
  - override /model/stage2d: default  # the 2D stage its results were measured with
sweep_name: convergence
# Its committed results were measured on the dense 3D backend (the default then).
model:
  stage3d:
    model:
      backend: dense
budget:
  stage2d:
    max_epochs: 8
    check_val_every_n_epoch: 2
  stage3d:
    max_epochs: 3
    limit_train_batches: 75
    limit_test_batches: 13
    check_val_every_n_epoch: 1000
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      seed: 0
      +row: bu_gtgeom,buol_gtgeom
