# Entry config of `python eval.py ckpt_path=PATH data=... split=test [save_predictions=DIR]`:
# the PRQ table of a 3D-stage checkpoint with the metric of its test loop, without training.
defaults:
  - predict
  - _self_

task_name: eval
input: data
# As for predict.py: true applies the run folder's overrides unchecked (a folder you trust).
trust_run_config: false
# Also write each frame's .npz (the format `python -m buol.evaluate` reads) into this folder.
save_predictions: null
meshes: false
preview: false

hydra:
  run:
    dir: ${paths.log_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
