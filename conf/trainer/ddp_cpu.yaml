# Data-parallel on CPU processes (gloo backend): trainer=ddp_cpu trainer.devices=2
accelerator: cpu
devices: 2
strategy: ddp          # on CPU, DDP uses the gloo backend
max_epochs: 32
precision: 32-true
log_every_n_steps: 10
deterministic: false
enable_progress_bar: true
gradient_clip_val: null
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
