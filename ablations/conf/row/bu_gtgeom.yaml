# @package _global_
# Geometry diagnostic row "bu_gtgeom": model=bu lifting the trained 2D model's semantics and
# centers at the ground-truth depth and multi-plane occupancy (model.stage3d.oracle2d=[depth,
# occupancy2d]): how much PRQ the 2D depth error costs this variant.
defaults:
  - override /model: bu
  - override /assignment: semantic
model:
  stage3d:
    oracle2d: [depth, occupancy2d]
row_name: bu_gtgeom
