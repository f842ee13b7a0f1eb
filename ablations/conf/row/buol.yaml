# @package _global_
# Ablation row "buol": model=buol with assignment=semantic.
defaults:
  - override /model: buol
  - override /assignment: semantic
row_name: buol
