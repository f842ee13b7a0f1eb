# BU-3D: BU with instances grouped by predicted 3D centers (3D center head, voxel offsets).
defaults:
  - stage2d: wide_depth_si  # the wider depth decoder + scale-invariant term; model/stage2d=default: the narrower
  - stage3d: default
  - _self_
name: bu_3d
# Instance-channel assignments this variant accepts (assignment=...; the first is the default).
assignments: [semantic]
stage3d:
  lifting:
    mode: surface
  model:
    fusion: concat
    center_head: true
  loss:
    offset_key: offset3d_voxel
  grouping: centers3d
