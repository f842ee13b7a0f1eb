_target_: lightning.Trainer
accelerator: auto
devices: 1
num_nodes: 1  # trainer.num_nodes=2 with trainer=ddp on a cluster (docs/cluster.md)
# buol.precision: on a CUDA GPU bf16-mixed if it computes bfloat16, else 16-mixed; on a CPU
# bf16-mixed with native bfloat16 (AVX512-BF16, AMX), else 32-true: emulated bfloat16 took 2.46x
# the time of 32-true on an AVX-512 Xeon, 11x on an AVX2-only EPYC (docs/speed2d.md).
precision: ${buol.precision:}
log_every_n_steps: 10
enable_progress_bar: true
fast_dev_run: false
deterministic: false
gradient_clip_val: null
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
num_sanity_val_steps: 0
