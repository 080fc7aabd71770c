# Lightning callbacks of a run, one node each (instantiated by moedrive.cli.trainer_parts.build_callbacks).
# Add your own on the command line: +callbacks.my_cb._target_=my_package.MyCallback +callbacks.my_cb.arg=1
# or drop one: ~callbacks.lr_monitor
checkpoints:                  # checkpoints/best.ckpt (by checkpoint.monitor) and checkpoints/last.ckpt
  _target_: moedrive.cli.trainer_parts.run_checkpoints
  dirpath: ${hydra:runtime.output_dir}/checkpoints
  monitor: ${checkpoint.monitor}
  mode: ${checkpoint.mode}
  every_n_train_steps: ${checkpoint.every_n_train_steps}
lr_monitor:                   # the learning rate in the loggers (skipped when logger=none)
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
progress_bar:                 # rich on an interactive terminal, plain text otherwise (SLURM, pipes)
  _target_: moedrive.cli.trainer_parts.progress_bar
  enabled: ${trainer.enable_progress_bar}
  plain_refresh_rate: 50      # batches between two plain-text updates when not interactive
