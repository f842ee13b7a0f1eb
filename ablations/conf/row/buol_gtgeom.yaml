# @package _global_
# Geometry diagnostic row "buol_gtgeom": model=buol lifting the trained 2D model's semantics and
# centers at the ground-truth depth and multi-plane occupancy (model.stage3d.oracle2d=[depth,
# occupancy2d]): how much PRQ the 2D depth error costs this variant.
defaults:
  - override /model: buol
  - override /assignment: semantic
model:
  stage3d:
    oracle2d: [depth, occupancy2d]
row_name: buol_gtgeom
