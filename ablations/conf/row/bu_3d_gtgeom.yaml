# @package _global_
# Geometry diagnostic row "bu_3d_gtgeom": model=bu_3d lifting the trained 2D model's semantics at
# the ground-truth depth and multi-plane occupancy (model.stage3d.oracle2d=[depth,
# occupancy2d]): whether BU > BU-3D (2D against 3D instance centers) holds once the 2D depth
# error is taken out.
defaults:
  - override /model: bu_3d
  - override /assignment: semantic
model:
  stage3d:
    oracle2d: [depth, occupancy2d]
row_name: bu_3d_gtgeom
