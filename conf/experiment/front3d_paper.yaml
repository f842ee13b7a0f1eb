# @package _global_
# The paper's 3D-Front settings: ResNet-50, 320 x 240 input with 2D outputs at 160 x 120, 256^3
# voxels of 3 cm, 100 planes (the official code; the paper's text says 128: data.num_planes=128).
#   2D: Adam 1e-4 with polynomial decay, 50k iterations, batch 32
#   3D: Adam 5e-4 dropped x0.1 at 32k and 38k, 40k iterations, batch 8 (the official configs
#       use 1e-4 and batch 1 per GPU; see the README's departures)
#   python train.py data=front3d data.root=/path/to/front3d experiment=front3d_paper trainer=gpu
defaults:
  - override /data: front3d
model:
  stage2d:
    model:
      backbone: resnet50
      aspp_rates: [3, 6, 9]
      semantic_aspp: 256
      semantic_project: [128, 64, 32]
      semantic_decoder: 256
      semantic_head: 256
      instance_aspp: 256
      instance_project: [64, 32, 16]
      instance_decoder: 128
      instance_head: 32
      depth_decoder: [1024, 512, 256, 128, 64]
      depth_mff: 16
      depth_head: 128
      depth_mff_project: null
    loss:
      depth: 10.0
      gradient: 10.0
      normal: 10.0
    optimizer:
      lr: 1.0e-4
  stage3d:
    model:
      stem_channels: 32
      encoder_channels: [32, 64, 128, 256]
      decoder_channels: [64, 32, 32]
      skip_channels: [64, 32, 16]
      aspp_rates: [3, 6, 9]
      decoder_kernel: 5
      norm: instance
      stem_block: residual  # the official stem: a BasicBlock per branch, 16 + 16 channels
      semantic_prior: false
    grouping_options:
      surface_threshold: 1.5
    optimizer:
      lr: 5.0e-4
    scheduler:
      _target_: torch.optim.lr_scheduler.MultiStepLR
      _partial_: true
      milestones: [32000, 38000]
      gamma: 0.1
budget:
  stage2d:
    max_steps: 50000
    max_epochs: -1
    batch_size: 32
    # Every 5000 iterations across epochs (Lightning counts within an epoch unless this is null).
    val_check_interval: 5000
    check_val_every_n_epoch: null
  stage3d:
    max_steps: 40000
    max_epochs: -1
    batch_size: 8
    val_check_interval: 5000
    check_val_every_n_epoch: null
