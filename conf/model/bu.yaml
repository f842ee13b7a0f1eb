# BU: bottom-up without occupancy-aware lifting (semantics lifted on the predicted surface).
defaults:
  - stage2d: wide_depth_si  # the wider depth decoder + scale-invariant term; model/stage2d=default: the narrower
  - stage3d: default
  - _self_
name: bu
# Instance-channel assignments this variant accepts (assignment=...; the first is the default).
assignments: [semantic]
stage3d:
  lifting:
    mode: surface
  model:
    fusion: concat
  grouping: centers2d
