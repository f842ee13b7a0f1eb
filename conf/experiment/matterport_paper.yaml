# @package _global_
# The paper's Matterport3D settings: those of experiment=front3d_paper (the official
# configs/matterport.yaml differs from configs/front.yaml only in the data), on Dahnert et al.'s
# preprocessed Matterport3D (conf/data/matterport.yaml: per-frame cameras, the room mask, 12
# classes with the ceiling, no small-instance weighting), grouped with the official Matterport
# surface threshold |geometry| < 2.0 voxels, and scored as the official code scores it (PRQ at
# 128^3 with |df| < 2, buol.metrics.protocol).
#   Check the data first (every frame of every split, exits 1 naming each bad file):
#     python -m buol.data.check /path/to/matterport --dataset matterport
#   then train:
#     python train.py experiment=matterport_paper data.root=/path/to/matterport trainer=gpu
# The official code starts Matterport training from its released 3D-Front model. This config's
# 2D stage starts from ImageNet (pretrained=imagenet, set by front3d_paper, as the official
# 2D backbone); ckpt_2d=PATH freezes a trained 2D model as it is (no 2D training on
# Matterport), a departure from the official fine-tuning.
defaults:
  - front3d_paper
  - override /data: matterport
  - _self_
model:
  stage3d:
    grouping_options:
      surface_threshold: 2.0  # post_processing_3d.py on Matterport (1.5 on 3D-Front)
