# @package _global_
# Ablation row "td_pd_category": model=td_pd with assignment=category.
defaults:
  - override /model: td_pd
  - override /assignment: category
row_name: td_pd_category
