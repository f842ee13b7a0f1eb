# The 3D stage: lifting + 3D model trained with the 2D model frozen; evaluated with PRQ.
_target_: buol.lit.Stage3D
grid_size: ${data.grid_size}
voxel_size: ${data.voxel_size}
num_planes: ${data.num_planes}
lifting:
  _target_: buol.models.Lifting
  mode: occupancy
  assignment: semantic
model:
  _target_: buol.models.Model3D
  fusion: hadamard
loss:
  _target_: buol.models.Loss3D
grouping: centers2d
metric:
  _target_: buol.metrics.PanopticReconstructionQuality
  protocol: dahnert
  dataset: ${data.dataset}
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 5.0e-4
scheduler:
  _target_: torch.optim.lr_scheduler.MultiStepLR
  _partial_: true
  milestones: [1000000]
  gamma: 0.1
