# Data-parallel on GPUs (NCCL): trainer=ddp trainer.devices=N
accelerator: gpu
devices: -1
strategy: ddp
max_epochs: 32
precision: 32-true
log_every_n_steps: 10
deterministic: false
enable_progress_bar: true
gradient_clip_val: null
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
