# Entry config of `python train.py`: the 2D stage (cached), the 3D stage with the 2D model
# frozen, then the test split. Pick a variant with model=td_pd|bu|bu_3d|buol and, for td_pd, an
# instance-channel assignment with assignment=random|category.
defaults:
  - _self_
  - paths: default
  - data: synthetic
  - lengths: paper
  - model: buol
  - assignment: null
  - trainer: default
  - callbacks: default  # callbacks=early_stopping|none (conf/callbacks)
  - logger: [csv, wandb_offline]  # logger=csv|wandb|tensorboard|none or a list: [csv,tensorboard]
  - experiment: null
  - debug: null  # debug=default|fdr|limit|overfit|profiler (conf/debug)
  - hparams_search: null  # hparams_search=optuna (conf/hparams_search/optuna.yaml)

# Name of the task: the run folders go to ${paths.log_dir}/${task_name}/ (as predict / eval).
task_name: train
# Tags of the run (wandb tags; also in the saved config): tags=[mine,v2] or +tags=... .
tags: ["${model.name}", "seed${seed}"]
# Print the composed config as a tree at start and save it to <run dir>/config_tree.log.
print_config: true
seed: 0
# all: 2D stage then 3D stage then test; 2d / 3d: only that stage (3d needs a 2D checkpoint).
stage: all
# A 2D checkpoint to use instead of training / reusing the cached one.
ckpt_2d: null
# Resume an interrupted run from a Lightning checkpoint of either stage (detected from the file).
ckpt_path: null
# A released BUOL file (front3d.pth) to start the 3D stage from, as the official Matterport3D
# model starts from the 3D-Front one: its frozen 2D model and its 3D weights (no 2D stage;
# experiment=front3d_paper or matterport_paper; buol.official.init).
init_3d: null
# Checkpoints (ckpt_path, ckpt_2d; predict.py ckpt= and eval.py too) are unpickled without
# running code: a file that needs any other object than tensors and plain data is refused.
# true loads such a file anyway (torch.load weights_only=False): only for a file you trust.
trust_checkpoint: false
# Reuse a cached 2D checkpoint trained with the same 2D model config, data, seed, 2D budget
# and trainer config, precision included (buol.stage2d_cache.stage2d_key).
cache_2d: true
# Seconds a run waits for another run training the same 2D model (it then reuses that model).
cache_2d_lock_timeout: 86400
# Value returned to Hydra sweepers.
optimized_metric: test/prq
# checkpoints_<stage>/last.ckpt, rewritten atomically (buol.checkpointing.ResumableCheckpoint,
# callbacks.resumable_checkpoint of conf/callbacks/default.yaml) every N optimizer steps and/or
# every M epochs (null: never), at the end of training, and on SIGTERM / SIGINT (then the run
# exits). A run folder holding one resumes from it by itself.
checkpoint:
  every_n_train_steps: 1000
  every_n_epochs: 1

# Training budget per stage (merged into the trainer config of that stage): the CPU demo of
# `make train`, sized for about 20 minutes on 2 cores, install and data included (measured:
# docs/benchmarks.md, "make train").
# The ablation sweep (ablations/conf/sweep/ablation.yaml) sets its own 2D epochs, hence its own
# 2D cache key.
# The 2D model learns from scratch and its depth decides the walls: at 4 epochs the wall scored
# 3-5 PRQ, at 7 17-21 (docs/benchmarks.md). The 3D stage (sparse backend) passes twice over
# the 1000 training frames (250 steps), as in the ablation.
budget:
  stage2d:
    max_epochs: 7
    # Validate after the last epoch only (val thing mIoU and depth error in val_metrics_2d.json):
    # each pass is about 10 s; check_val_every_n_epoch=1 logs them per epoch.
    check_val_every_n_epoch: ${.max_epochs}
  stage3d:
    max_epochs: 2
    limit_train_batches: null
    limit_test_batches: 13  # the first 104 test frames, as in the ablation
    # The test split is scored after training; a validation PRQ pass would cost another ~1 min.
    check_val_every_n_epoch: 1000

hydra:
  run:
    # Microseconds: two runs started in the same second get two folders (run() also refuses a
    # folder that another live run holds).
    dir: ${paths.log_dir}/${task_name}/runs/${model.name}/${now:%Y-%m-%d_%H-%M-%S_%f}
  sweep:
    dir: ${paths.log_dir}/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S_%f}
    subdir: ${hydra.job.num}_${oc.select:row_name,${model.name}}_seed${seed}
  job:
    chdir: false
