defaults:
  - default
accelerator: gpu
# bf16 (Ampere / A100 or newer): the memory recipe of experiment=front3d_paper assumes it;
# 16-mixed on older cards.
precision: bf16-mixed
