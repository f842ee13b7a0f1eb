# Dahnert et al.'s preprocessed 3D-Front at paper scale: 320 x 240 images, 256^3 voxels of 3 cm,
# 100 planes of 6 cm (the official code; the paper says 128). Give the root on the command line:
# data.root=/path/to/front3d (it holds <scene>/ folders, *_list.txt and frustum_mask.npz).
_target_: buol.data.datamodule.BuolDataModule
_convert_: all
root: ???
dataset: front3d
batch_size: 1
num_workers: 4
image_size: [320, 240]  # (W, H)
downsample: 2  # 2D outputs and lifting at 160 x 120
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
  small_instance_weight: 3.0  # SMALL_INSTANCE_WEIGHT of configs/front.yaml
limit_frames: null
pin_memory: true
check: true  # check every frame the run reads before training (buol.data.quick_check)
synthetic: null
