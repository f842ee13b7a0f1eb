# @package _global_
# Depth diagnostic row "bu_err0": the row bu lifting the trained depth with 0 % of its error
# (model.stage3d.depth_error_scale, +sweep=depth_error).
defaults:
  - bu
model:
  stage3d:
    depth_error_scale: 0.0
row_name: bu_err0
