# CSV always; wandb offline (no account needed; `wandb sync <run dir>` uploads later).
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${paths.output_dir}
  name: csv
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: buol
  save_dir: ${paths.output_dir}
  offline: true
  group: ${oc.select:sweep_name,single}/${model.name}
  job_type: train
  tags: ["${model.name}", "seed${seed}"]
