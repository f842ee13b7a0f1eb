# @package _global_
# Prior A/B row "buol_gt2d_noprior": model=buol on ground-truth 2D (model.stage3d.oracle2d), semantic prior off.
defaults:
  - override /model: buol
  - override /assignment: semantic
model:
  stage3d:
    oracle2d: true
    model:
      semantic_prior: false
row_name: buol_gt2d_noprior
