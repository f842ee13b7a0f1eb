# @package _global_
# Ablation row "td_pd_random": model=td_pd with assignment=random.
defaults:
  - override /model: td_pd
  - override /assignment: random
row_name: td_pd_random
