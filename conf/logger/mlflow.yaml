# MLflow with a local file store in <run dir>/mlruns (pip install 'moedrive[mlflow]');
# view with: mlflow ui --backend-store-uri <run dir>/mlruns. A server: logger.mlflow.tracking_uri=http://...
mlflow:
  _target_: lightning.pytorch.loggers.MLFlowLogger
  experiment_name: moedrive
  run_name: ${run_name}
  tracking_uri: file:${hydra:runtime.output_dir}/mlruns
