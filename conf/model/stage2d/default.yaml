# The 2D stage: one 2D model shared by every variant (semantics, centers, offsets, depth,
# multi-plane occupancy), trained once per seed and reused from the cache.
_target_: buol.lit.Stage2D
dataset: ${data.dataset}
# Re-estimate the BatchNorm statistics on this many training batches after the last step
# (buol.models.bn_recalibration; 0 = off, as the official training). Measured on the ablation's
# 4-epoch models: val depth error 0.62 -> 0.53 m where the running statistics lagged most
# (docs/speed2d.md); off by default until the ablation is re-run with it.
bn_recalibration_batches: 0
model:
  _target_: buol.models.model2d.Model2D
  backbone: resnet18
  # A local path to a torchvision ResNet state dict, or imagenet: torchvision's V1 weights,
  # downloaded once into the torch hub cache (experiment=front3d_paper sets it). null: random.
  pretrained: null
  num_classes: 13
  num_planes: ${data.num_planes}
  image_size: ${data.image_size}
  # Start value of the depth head's bias, metres: about the mean valid depth of the synthetic
  # benchmark's 1000 training frames (2.64 m); null = PyTorch's initialisation (official). The
  # head otherwise starts near 0 m and the first epoch spends itself on the offset (seeds 1-2
  # were 13.0 and 2.4 m off after it). Measured at the 4-epoch budget, seeds 0-2: val depth
  # error 0.434 / 0.523 / 0.453 -> 0.407 / 0.409 / 0.385 m, thing mIoU 79.8 / 81.7 / 82.0 ->
  # 81.2 / 83.9 / 83.5 % (docs/depth2d.md).
  depth_bias_init: 2.6
loss:
  _target_: buol.models.losses2d.Loss2D
  # Official weights (configs/front.yaml of chtsy/buol) except depth / gradient / normal, 10 there:
  # trained from scratch for a few hundred CPU steps, the x10 depth terms dominated the shared
  # backbone and the model predicted no thing pixel at all (measured); at the 4-epoch budget x10
  # gave val thing mIoU 61.5 / 66.0 % against 79.8 / 80.4 (seeds 0, 3; docs/departures.md).
  # experiment=front3d_paper restores 10.
  semantic: 1.0
  center: 200.0
  offset: 0.01
  depth: 1.0
  gradient: 1.0
  normal: 1.0
  occupancy: 0.1
  # Panoptic-DeepLab's hard-pixel mining (the CE of the 20 % hardest pixels): from scratch on
  # the CPU the plain CE of BUOL's code left every thing class below 10 % IoU after 2 epochs
  # (val thing mIoU 1.1 %), the stuff pixels dominating it; experiment=front3d_paper sets 1.0.
  semantic_top_k: 0.2
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 2.0e-3  # short from-scratch CPU schedule; the paper's 1e-4 is in experiment=front3d_paper
scheduler:
  _target_: torch.optim.lr_scheduler.PolynomialLR
  _partial_: true
  power: 0.9
