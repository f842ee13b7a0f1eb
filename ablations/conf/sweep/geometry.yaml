# @package _global_
# What the trained 2D model's depth costs BU and BUOL (the diagnosis of BUOL < BU): the
# ablation's rows bu and buol again, lifting the same cached 2D model's semantics and centers at
# the ground-truth depth and multi-plane occupancy. Same 2D key, data, budget and seeds as the
# ablation sweep (it builds on that sweep's config, so the cache hands both sweeps the
# same 2D model), so each row pairs with that sweep's bu / buol of its seed. Its results with the
# 4-epoch 2D stage are in ablations/results/epochs4/geometry, the 12 cm ones (8-epoch 2D) in
# ablations/results/voxel12/geometry, the 10-epoch ones in ablations/results/wide10/geometry.
#   python -m ablations.run --jobs 2 +sweep=geometry      (report in ablations/results/geometry)
defaults:
  - ablation  # its logger, 2D stage and 2D budget: one cached 2D model per seed for both
  - _self_
sweep_name: geometry
hydra:
  sweeper:
    params:
      seed: 0,1,2
      +row: bu_gtgeom,buol_gtgeom
