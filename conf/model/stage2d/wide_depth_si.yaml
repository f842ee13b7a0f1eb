# model/stage2d/default with the depth decoder twice as wide and Eigen et al.'s scale-invariant
# depth term: the best depth measured at CPU scale (docs/depth2d.md, "The combined levers"), the
# 2D stage of every variant (conf/model/*.yaml) and of the ablation sweeps (14 epochs there).
# bf16-mixed, seeds 0-2 at 6 epochs: val depth 0.353-0.359 -> 0.324-0.327 m, thing mIoU -1.1 to
# +0.1 points; at 14 epochs 0.285-0.288 m; 1.17x the 2D training time. model/stage2d=default
# selects the narrower one (the paper experiments build on it).
defaults:
  - default
  - _self_
model:
  depth_decoder: [128, 64, 32, 16, 16]
  depth_mff: 8
  depth_head: 16
  depth_mff_project: 16
loss:
  depth_si: 5.0
