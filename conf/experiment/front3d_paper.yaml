# @package _global_
# The paper's 3D-Front settings: ResNet-50, 320 x 240 input with 2D outputs at 160 x 120, 256^3
# voxels of 3 cm, 100 planes (the official code; the paper's text says 128: data.num_planes=128).
#   2D: Adam 1e-4 with polynomial decay, 50k iterations, batch 32
#   3D: Adam 5e-4 dropped x0.1 at 32k and 38k, 40k iterations, batch 8 (the official configs
#       use 1e-4 and batch 1 per GPU; see docs/departures.md)
#   python train.py data=front3d data.root=/path/to/front3d experiment=front3d_paper trainer=gpu
# Fits one 80 GB GPU (trainer=gpu) through the sparse 3D backend and the batch recipe below.
defaults:
  - override /data: front3d
  - override /model/stage2d: default  # the paper's losses: no scale-invariant depth term
model:
  stage2d:
    model:
      backbone: resnet50
      # torchvision's V1 ImageNet ResNet-50 (resnet50-19c8e357), as the official code starts;
      # downloaded once into the torch hub cache, or pretrained=/path/to/resnet50-19c8e357.pth.
      pretrained: imagenet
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
      depth_bias_init: null  # PyTorch's initialisation, as the official code
      align_corners: true  # the official decoders upsample corner to corner
      aspp_pooling_bias: false  # the official ASPP pooling conv has no bias
    loss:
      semantic_top_k: 1.0  # plain CE, as in BUOL's code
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
      head_kernel: 5  # the official heads: a 5^3 conv at the head width, then 1^3 (PAPER_SCALE)
      # The official instance branch always holds the 3D center head (trained, not used by the
      # grouping), so the released weights load only into a model that has it.
      center_head: true
      # The official sparse network (docs/sparse3d.md): 1.17 GiB of activations per 256^3
      # sample in float32 (benchmarks/model3d.py --paper, CPU), against 12.6 GiB in bf16 dense.
      backend: sparse
      # Activation checkpointing (buol.models.model3d): not needed by the recipe below;
      # "all" takes ~25 % off the activations for ~1/3 more 3D compute (docs/cluster.md).
      checkpointing: none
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
    max_steps: 40000  # optimizer steps, each of the paper's effective batch of 8
    max_epochs: -1
    limit_train_batches: null  # every training frame and every test frame (the CPU demo
    limit_test_batches: null   # of conf/train.yaml scores a subset)
    # Effective batch 8 = batch_size x GPUs x accumulate_grad_batches. On the sparse backend a
    # 256^3 sample holds 1.17 GiB of activations (float32) beside its ~1.5 GiB of dense lifted
    # inputs and targets, so the paper's 8 fit one 80 GB GPU without accumulation (measured on
    # the CPU; not yet run on a GPU: benchmarks/gpu_smoke.py checks it). The dense backend
    # (12.6 GiB per sample in bf16) needs batch_size=4 accumulate_grad_batches=2. With
    # trainer=ddp: 4 x 2 GPUs x 1, 2 x 4 x 1, 1 x 8 x 1 (official).
    batch_size: 8
    accumulate_grad_batches: 1
    val_check_interval: 5000
    check_val_every_n_epoch: null
