# @package _global_
# How good the trained depth has to be: the ablation's rows bu and buol again, on the same cached
# 2D model, lifting its depth with 0 %, 50 % and 80 % of its error (d* + s (d - d*) where the
# ground truth d* is valid; model.stage3d.depth_error_scale). Everything else is the model's,
# the multi-plane occupancy of BUOL included: at 0 % the rows differ from the geometry sweep's
# *_gtgeom rows by that occupancy only. Its committed results were measured on the ablation's
# earlier 2D stage (default, 6 epochs), where 80 % of the models' 0.35-0.36 m is about the
# 0.30 m target. Same 2D key, data, budget and seeds as the ablation sweep, so each row
# pairs with that sweep's bu / buol of its seed.
#   python -m ablations.run --jobs 2 +sweep=depth_error seed=0   (report in ablations/results/depth_error)
defaults:
  - ablation  # its logger, 2D stage and 2D budget: one cached 2D model per seed for both
  - _self_
sweep_name: depth_error
hydra:
  sweeper:
    params:
      seed: 0,1,2
      +row: bu_err80,buol_err80,bu_err50,buol_err50,bu_err0,buol_err0
