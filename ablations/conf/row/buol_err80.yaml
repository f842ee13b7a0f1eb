# @package _global_
# Depth diagnostic row "buol_err80": the row buol lifting the trained depth with 80 % of its error
# (model.stage3d.depth_error_scale, +sweep=depth_error).
defaults:
  - buol
model:
  stage3d:
    depth_error_scale: 0.8
row_name: buol_err80
