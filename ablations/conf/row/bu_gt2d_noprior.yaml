# @package _global_
# Prior A/B row "bu_gt2d_noprior": model=bu on ground-truth 2D (model.stage3d.oracle2d), semantic prior off.
defaults:
  - override /model: bu
  - override /assignment: semantic
model:
  stage3d:
    oracle2d: true
    model:
      semantic_prior: false
row_name: bu_gt2d_noprior
