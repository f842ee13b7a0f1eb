# @package _global_
# Both ablation tables of the paper in one multirun: the four variants (Table 4) plus TD-PD with
# category-sorted channels (Table 5), three seeds each. Every row sees the same data, budget and
# seeds; the 2D stage is trained once per seed (cache) and shared by every row of that seed.
# The 2D stage: model/stage2d=wide_depth_si (the depth decoder twice as wide plus the
# scale-invariant depth term, docs/depth2d.md "The combined levers") for 14 epochs over 1000
# frames, validated after each (set here, so it does not follow changes of the default budget;
# before: 10 epochs of it, 0.304-0.308 m val depth; the default 2D stage for 6 epochs, 0.35-0.36
# m; and 4 before that, at which the seeds' thing mIoU spread 6.8 points, against 1.3 at 6).
# Then per row 2 passes of the 3D stage (sparse backend) over the 1000 training frames (250
# batches of 8; 75 before the sparse backend) and the first 104 test frames (13 batches).
#   python -m ablations.run --jobs 2     (= make ablations)
defaults:
  - override /logger: default
  - override /model/stage2d: wide_depth_si
sweep_name: ablation
budget:
  stage2d:
    max_epochs: 14
    check_val_every_n_epoch: 1
  stage3d:
    max_epochs: 2
    limit_train_batches: null
    limit_test_batches: 13
    check_val_every_n_epoch: 1000  # no validation pass: the test split is what is reported
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      seed: 0,1,2
      +row: td_pd_random,td_pd_category,bu_3d,bu,buol
