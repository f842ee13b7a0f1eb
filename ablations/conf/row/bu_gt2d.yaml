# @package _global_
# Prior A/B row "bu_gt2d": model=bu on ground-truth 2D (model.stage3d.oracle2d), semantic prior on (band).
defaults:
  - override /model: bu
  - override /assignment: semantic
model:
  stage3d:
    oracle2d: true
    model:
      semantic_prior: true
row_name: bu_gt2d
