# submitit's local executor: each job of a multirun in its own process, all started at once
# (the SLURM path on one machine, for testing):
#   python train.py -m hydra/launcher=local seed=0,1
# Output of job N: <sweep dir>/.submitit/<id>/<id>_0_log.out|err.
defaults:
  - submitit_local
timeout_min: 720
