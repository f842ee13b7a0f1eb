# BUOL: occupancy-aware lifting (paper eq. 2-3), 3D refinement, grouping by 2D centers.
defaults:
  - stage2d: default
  - stage3d: default
  - _self_
name: buol
stage3d:
  lifting:
    mode: occupancy
    assignment: semantic
  model:
    fusion: hadamard
  grouping: centers2d
