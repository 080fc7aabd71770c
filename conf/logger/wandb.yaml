# Weights & Biases (pip install 'moedrive[wandb]'). Offline by default: the run is written under
# <run dir>/wandb/ and needs no network or account; `wandb sync <run dir>/wandb/offline-run-*` uploads it later.
# Online: logger.wandb.offline=false logger.wandb.project=<your project> (after `wandb login`).
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  save_dir: ${hydra:runtime.output_dir}
  name: ${run_name}
  project: moedrive
  offline: true
  log_model: false
