# BU-3D: BU with instances grouped by predicted 3D centers (3D center head, voxel offsets).
defaults:
  - stage2d: default
  - stage3d: default
  - _self_
name: bu_3d
stage3d:
  lifting:
    mode: surface
    assignment: semantic
  model:
    fusion: concat
    center_head: true
  loss:
    offset_key: offset3d_voxel
  grouping: centers3d
