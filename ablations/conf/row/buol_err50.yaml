# @package _global_
# Depth diagnostic row "buol_err50": the row buol lifting the trained depth with 50 % of its error
# (model.stage3d.depth_error_scale, +sweep=depth_error).
defaults:
  - buol
model:
  stage3d:
    depth_error_scale: 0.5
row_name: buol_err50
