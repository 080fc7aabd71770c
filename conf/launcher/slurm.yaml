# @package _global_
# Submit each multirun job to SLURM through submitit: moedrive fit -m +launcher=slurm experiment=a,b
defaults:
  - override /hydra/launcher: submitit_slurm
hydra:
  launcher:
    timeout_min: 1440
    gpus_per_node: 1
    tasks_per_node: 1
    cpus_per_task: 8
    mem_gb: 64
    partition: null
    nodes: 1
