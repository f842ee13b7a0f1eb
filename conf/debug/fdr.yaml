# @package _global_
# One batch through every stage, no loggers, no cache: `python train.py debug=fdr`.
defaults:
  - override /logger: csv
trainer:
  fast_dev_run: true
  enable_progress_bar: false
cache_2d: false
data:
  num_workers: 0
