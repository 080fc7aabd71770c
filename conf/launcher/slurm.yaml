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
    # preemption / time limit: SLURM signals the job signal_delay_s before the end; moedrive saves last.ckpt at
    # the current step and submitit requeues it up to max_num_timeout times; the requeued job resumes from the
    # run folder (docs/crash_safety.md)
    signal_delay_s: 120
    max_num_timeout: 3
