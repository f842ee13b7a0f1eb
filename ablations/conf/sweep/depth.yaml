# @package _global_
# The depth lever of the BUOL < BU diagnosis: the ablation's rows bu and buol on a 2D model trained
# with the paper's x10 depth / gradient / normal terms (rows *_depth10), everything else as in
# the ablation sweep of its time (2D 8 epochs, now 4; 75 3D batches, 104 test frames). Seed 0
# only: a probe of whether better depth restores BUOL > BU, not a change of the ablation's
# protocol.
#   python -m ablations.run --jobs 2 +sweep=depth      (report in ablations/results/depth)
defaults:
  - override /logger: default
  - override /model/stage2d: default  # the 2D stage its results were measured with
sweep_name: depth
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
    max_epochs: 1
    limit_train_batches: 75
    limit_test_batches: 13
    check_val_every_n_epoch: 1000
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      seed: 0
      +row: bu_depth10,buol_depth10
