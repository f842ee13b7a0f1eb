# Lightning callbacks of both stages: name -> {_target_: ...}, built per stage by
# buol.callbacks (which sets the checkpoint folder and leaves out what the run cannot use).
# Add one: +callbacks.NAME._target_=... ; drop one: callbacks.lr_monitor=null;
# callbacks=none builds none; callbacks=early_stopping adds early stopping on val/prq.
# `_stages_: [3d]` keeps an entry to those stages.
resumable_checkpoint:
  # checkpoints_<stage>/last.ckpt of the run folder, rewritten atomically; its periods are
  # the `checkpoint:` block of conf/train.yaml (none in a fast_dev_run, which cannot resume).
  _target_: buol.checkpointing.ResumableCheckpoint
  every_n_train_steps: ${checkpoint.every_n_train_steps}
  every_n_epochs: ${checkpoint.every_n_epochs}
  seed: ${seed}
epoch_timer:  # time/train_epoch_s: the wall time of every training epoch
  _target_: buol.callbacks.EpochTimer
lr_monitor:  # left out with logger=none (it needs a logger)
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
progress_bar:  # left out with trainer.enable_progress_bar=false
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: 1
