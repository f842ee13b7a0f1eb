# Entry config of `python predict.py ckpt_path=PATH input=IMAGE_OR_FOLDER intrinsics=...`: the same
# groups and defaults as train.py (so a run's model=/data=/experiment= overrides apply as they
# are), plus the prediction options. When the checkpoint lies in a train.py run folder, the
# run's .hydra/overrides.yaml is applied first, so ckpt_path= alone selects the right model.
defaults:
  - train
  - _self_

task_name: predict
# A 3D-stage checkpoint: a run's model3d.ckpt (weights only) or checkpoints_3d/last.ckpt;
# ckpt_path= as for train.py and eval.py, ckpt= is its alias (older commands).
ckpt_path: null
ckpt: null
# The run folder's overrides may select config options and set plain values, never a _target_,
# _args_, _partial_, _recursive_ or _convert_, nor a value naming a callable (buol.config_guard);
# true applies them unchecked: only for a run folder you trust.
trust_run_config: false
# An image file, a folder of images, or `data` for every frame of `split` of the data config.
input: ???
# Camera of the photos at their own size: 'intrinsics="fx,fy,cx,cy"' (pixels; quoted, or Hydra
# reads the commas as a sweep) | front3d | matterport | PATH.npy
intrinsics: null
# crop: largest centred region of the model's aspect ratio, then resize; resize: stretch;
# official: stretch with PIL's default filter, as the official demo.py. null: official for a
# released BUOL file (ckpt_path=front3d.pth), crop for buol's checkpoints.
fit: null
split: test
# With input=data: export the ground truth of each frame instead of predicting (no ckpt needed).
export_gt: false
# First N frames of the split (input=data); null = all.
limit: null
# Frames per forward; null = the 3D stage's batch size of training.
batch_size: null
device: cpu
out: ${paths.output_dir}
# Meshes: iso-surface of the unsigned distance field at this value, voxels. 0.5 puts the GT
# meshes of the real 3D-Front sample within 1.09 voxels (median) of its depth map, 1.0 (the outer
# face of the df < 1 shell that PRQ scores) 2.48 voxels in front of it (measured, docs/validation.md).
level: 0.5
meshes: true
preview: true
# Also write NAME_2d.npz: the 2D heads at the lifting resolution (depth, center, offset,
# occupancy_logits, semantic_logits, semantic, class_names; buol.predict.outputs2d).
save_2d: false
# Title of the preview images (null: the input's name and the model).
title: null

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
