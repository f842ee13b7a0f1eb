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
truncation: 3.0
targets:
  instance_rule: buol
  small_instance_weight: 1.0  # configs/matterport.yaml: no small-instance weighting
  void_center_weight: false  # BUOL's Matterport loader skips class-0 segments
limit_frames: null
pin_memory: true
synthetic: null
