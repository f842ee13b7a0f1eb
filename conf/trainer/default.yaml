_target_: lightning.Trainer
accelerator: auto
devices: 1
num_nodes: 1  # trainer.num_nodes=2 with trainer=ddp on a cluster (README)
precision: bf16-mixed  # AMX/AVX512-BF16 CPUs: ~35% less CPU time than 32-true (measured); use 32-true on older CPUs
log_every_n_steps: 10
enable_progress_bar: true
fast_dev_run: false
deterministic: false
gradient_clip_val: null
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
num_sanity_val_steps: 0
