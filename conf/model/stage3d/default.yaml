# The 3D stage: lifting + 3D model trained with the 2D model frozen; evaluated with PRQ.
_target_: buol.lit.Stage3D
dataset: ${data.dataset}
lifting:
  _target_: buol.models.lifting.Lifting
  mode: occupancy
  # The variant's first declared assignment (conf/model/<name>.yaml); assignment=... picks another.
  assignment: ${model.assignments[0]}
  grid_size: ${data.grid_size}
  voxel_size: ${data.voxel_size}
  depth_min: ${data.depth_min}
  depth_max: ${data.depth_max}
  num_planes: ${data.num_planes}
  plane_depth: ${data.plane_depth}
  # Lengths in metres from conf/lengths, converted to this grid (buol.geometry.lengths).
  surface_band: ${buol.voxels:${lengths.surface_band},${data.voxel_size}}  # voxels
  front_margin: ${buol.planes:${lengths.lift_front},${data.num_planes},${data.plane_depth}}
  back_margin: ${buol.planes:${lengths.lift_back},${data.num_planes},${data.plane_depth}}
model:
  _target_: buol.models.model3d.Model3D
  fusion: hadamard
  region_kernel: ${buol.kernel:${lengths.region_dilation},${data.voxel_size}}
  # dense: every voxel of the grid; sparse: the official sparse network (activations and norm
  # statistics only on the site sets), by gather-GEMM; masked: sparse semantics computed densely
  # (its exact reference, slow). One state dict loads into any of them. Sparse is 4-6x faster
  # per CPU step and scored higher in the one-seed dense/sparse A/B (docs/sparse3d.md).
  backend: sparse
  padding_kernel: ${buol.kernel:${lengths.sparse_padding},${data.voxel_size}}
  prune_kernels:
    - ${buol.kernel:${lengths.decoder_prune.0},${data.voxel_size}}
    - ${buol.kernel:${lengths.decoder_prune.1},${data.voxel_size}}
    - ${buol.kernel:${lengths.decoder_prune.2},${data.voxel_size}}
  truncation: ${data.truncation}
  # Log of the lifted 2D semantics added to the 3D semantic logits (a departure for the short
  # CPU schedules; experiment=front3d_paper turns it off).
  semantic_prior: true
  # ... read only in the visible band of the predicted depth (the same for every variant), so
  # BUOL's occupancy-aware region does not paint the visible class onto occluded voxels.
  prior_region: band
loss:
  _target_: buol.models.losses3d.Loss3D
  mask_kernel: ${..model.region_kernel}
  truncation: ${data.truncation}
grouping: centers2d
# Lift the ground-truth 2D targets instead of the 2D model's predictions: the 3D stage's upper
# bound (docs/results.md).
oracle2d: false
# Share of the 2D model's depth error kept where the ground truth is valid (1 = the model, 0 =
# the ground-truth depth): how good the trained depth has to be (+sweep=depth_error).
depth_error_scale: 1.0
# GiB of host memory for the frozen 2D model's outputs on the training frames, computed in the
# first 3D epoch and reused by the later ones (buol.lit.memo2d; the same outputs, so the same
# training); 0 recomputes them every epoch. The synthetic benchmark's 1000 frames take 1.2 GiB.
outputs2d_memory_gb: 2.0
grouping_options:
  surface_threshold: 1.5
  fill_radius: ${buol.voxels:${lengths.fill_radius},${data.voxel_size}}
metric:
  _target_: buol.metrics.PanopticReconstructionQuality
  _partial_: true
  protocol: buol
  dataset: ${data.dataset}
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-3  # one short CPU epoch; the paper's 5e-4 schedule is in experiment=front3d_paper
scheduler: null
