# BUOL: occupancy-aware lifting (paper eq. 2-3), 3D refinement, grouping by 2D centers.
defaults:
  - stage2d: wide_depth_si  # the wider depth decoder + scale-invariant term; model/stage2d=default: the narrower
  - stage3d: default
  - _self_
name: buol
# Instance-channel assignments this variant accepts (assignment=...; the first is the default).
assignments: [semantic]
stage3d:
  lifting:
    mode: occupancy
  model:
    fusion: hadamard
  grouping: centers2d
