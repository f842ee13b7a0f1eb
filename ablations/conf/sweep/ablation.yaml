# @package _global_
# Both ablation tables of the paper in one multirun: the four variants (Table 4) plus TD-PD with
# category-sorted channels (Table 5), two seeds each. Every row sees the same data, budget and
# seeds; the 2D stage is trained once per seed (cache) and shared by every row.
#   python train.py -m --config-dir ablations/conf +sweep=ablation
defaults:
  - override /logger: default
sweep_name: ablation
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      seed: 0,1
      +row: td_pd_random,td_pd_category,bu_3d,bu,buol
