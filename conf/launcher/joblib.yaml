# @package _global_
# Run multirun jobs in parallel local processes: moedrive fit -m +launcher=joblib experiment=a,b
defaults:
  - override /hydra/launcher: joblib
hydra:
  launcher:
    n_jobs: 2
