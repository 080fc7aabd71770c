# MLflow with a local SQLite store in <run dir>/mlflow.db and artifacts in <run dir>/mlartifacts
# (pip install 'moedrive[mlflow]', or mlflow-skinny plus sqlalchemy and alembic). Recent MLflow refuses a plain
# file store (file:...) unless MLFLOW_ALLOW_FILE_STORE=true; a SQLite store is accepted as installed.
# View with: mlflow ui --backend-store-uri sqlite:///<run dir>/mlflow.db. A server: logger.mlflow.tracking_uri=http://...
mlflow:
  _target_: lightning.pytorch.loggers.MLFlowLogger
  experiment_name: moedrive
  run_name: ${run_name}
  tracking_uri: sqlite:///${hydra:runtime.output_dir}/mlflow.db
  artifact_location: ${hydra:runtime.output_dir}/mlartifacts
