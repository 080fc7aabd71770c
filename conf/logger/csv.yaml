# Every logged value per step/epoch in <run dir>/logs/metrics.csv (the default; no extra package).
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${hydra:runtime.output_dir}
  name: logs
  version: ""
