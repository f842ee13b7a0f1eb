# @package _global_
# Prior A/B row "buol_gt2d": model=buol on ground-truth 2D (model.stage3d.oracle2d), semantic prior on (band).
defaults:
  - override /model: buol
  - override /assignment: semantic
model:
  stage3d:
    oracle2d: true
    model:
      semantic_prior: true
row_name: buol_gt2d
