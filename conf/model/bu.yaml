# BU: bottom-up without occupancy-aware lifting (semantics lifted on the predicted surface).
defaults:
  - stage2d: default
  - stage3d: default
  - _self_
name: bu
stage3d:
  lifting:
    mode: surface
    assignment: semantic
  model:
    fusion: concat
  grouping: centers2d
