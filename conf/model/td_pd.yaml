# TD-PD: top-down baseline (Dahnert et al. + Panoptic-DeepLab): 2D instance masks lifted into
# K instance channels; instances are read off the channel argmax.
defaults:
  - stage2d: wide_depth_si  # the wider depth decoder + scale-invariant term; model/stage2d=default: the narrower
  - stage3d: default
  - _self_
name: td_pd
# Instance-channel assignments this variant accepts (assignment=...; the first is the default).
assignments: [random, category]
stage3d:
  lifting:
    mode: instance
    num_channels: 16
    lift_semantics: true  # for the 3D semantic prior only, as every variant gets it
  model:
    fusion: instance
    instance_channels: 17  # K + 1: channel 0 is "no instance"
  grouping: channels
