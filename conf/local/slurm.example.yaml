# Copy to conf/local/slurm.yaml (git-ignored) and fill in your cluster's values; they become
# the defaults of hydra/launcher=slurm (keys of hydra_submitit_launcher's SlurmQueueConf).
partition: gpu
account: my_project
timeout_min: 1440  # minutes
mem_gb: 64  # per node
# setup: ["source /path/to/buol/.venv/bin/activate"]  # commands run before srun
