# Dahnert et al.'s preprocessed Matterport3D (per-frame cameras, ceiling is a class) at paper
# scale. Give the root on the command line: data.root=/path/to/matterport.
_target_: buol.data.datamodule.BuolDataModule
_convert_: all
root: ???
dataset: matterport
batch_size: 1
num_workers: 4
image_size: [320, 240]  # (W, H)
downsample: 2
grid_size: 256
voxel_size: 0.03
depth_min: 0.4
depth_max: 6.0
num_planes: 100
plane_depth: 6.0
# Lengths in metres from conf/lengths, converted to this grid (buol.geometry.lengths).
truncation: ${buol.truncation:${lengths.truncation},${data.voxel_size}}  # voxels
targets:
  occupancy_dilation: ${buol.planes:${lengths.occupancy_dilation},${data.num_planes},${data.plane_depth}}
  occupancy_mask_dilation: ${buol.planes:${lengths.occupancy_mask_dilation},${data.num_planes},${data.plane_depth}}
  instance_rule: buol
  small_instance_weight: 1.0  # configs/matterport.yaml: no small-instance weighting
  void_center_weight: false  # BUOL's Matterport loader skips class-0 segments
limit_frames: null
pin_memory: true
check: true  # check every frame the run reads before training (buol.data.quick_check)
synthetic: null
