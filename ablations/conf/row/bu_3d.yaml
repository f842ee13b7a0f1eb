# @package _global_
# Ablation row "bu_3d": model=bu_3d with assignment=semantic.
defaults:
  - override /model: bu_3d
  - override /assignment: semantic
row_name: bu_3d
