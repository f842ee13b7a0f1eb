# The 2D stage: one 2D model shared by every variant (semantics, centers, offsets, depth,
# multi-plane occupancy), trained once per seed and reused from the cache.
_target_: buol.lit.Stage2D
model:
  _target_: buol.models.model2d.Model2D
  backbone: resnet18
  pretrained: null  # local path to a torchvision ResNet state dict; nothing is downloaded
  num_classes: 13
  num_planes: ${data.num_planes}
  image_size: ${data.image_size}
loss:
  _target_: buol.models.losses2d.Loss2D
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-3
scheduler:
  _target_: torch.optim.lr_scheduler.PolynomialLR
  _partial_: true
  power: 0.9
