# @package _global_
# Depth diagnostic row "buol_err0": the row buol lifting the trained depth with 0 % of its error
# (model.stage3d.depth_error_scale, +sweep=depth_error).
defaults:
  - buol
model:
  stage3d:
    depth_error_scale: 0.0
row_name: buol_err0
