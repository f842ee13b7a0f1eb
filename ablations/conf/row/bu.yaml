# @package _global_
# Ablation row "bu": model=bu with assignment=semantic.
defaults:
  - override /model: bu
  - override /assignment: semantic
row_name: bu
