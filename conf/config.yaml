# moedrive's primary config. Compose with e.g.
#   moedrive fit experiment=geminus data=synthetic trainer.max_epochs=3
defaults:
  - schema/loss@loss            # LossWeights (moedrive/models/losses.py): the paper's weights, typed
  - schema/optimizer@optimizer  # OptimizerConfig (moedrive/cli/schema.py); before data=, which may set lr
  - model: tcp
  - data: synthetic
  - trainer: cpu
  - logger: csv           # tensorboard | wandb | mlflow | many | none (conf/logger/)
  - callbacks: default    # conf/callbacks/; add one with +callbacks.<name>._target_=...
  - experiment: geminus
  - _self_

command: fit          # set by the CLI verb (fit / validate / test / predict)
seed: 0
experiment_name: ${hydra:runtime.choices.experiment}
run_name: ${experiment_name}_${data.dataset.name}
ckpt_path: null       # test/validate/predict: the checkpoint to evaluate; fit: resume from it
resume: true          # fit: resume from <run dir>/checkpoints/last.ckpt when its config.yaml equals this run's

# loss: the paper's weights (Section IV.A), from the schema LossWeights: loss.traj=1.0, loss.feature=0.05, ...
#   (the router's own terms are weighted in its config: model.router.scenario_weight, balance_weight)
# optimizer: Adam 1e-4, weight decay 1e-7, lr halved after epoch 30 (OptimizerConfig); data=synthetic sets lr
# Print them with: moedrive fit --cfg job

runtime:              # image-encoder speed-ups, each tested to match eager fp32 (docs/performance.md)
  channels_last: null   # null: on when training on CUDA, off on CPU
  bf16: null            # null: bf16 autocast on CUDA, off on CPU (slower there)
  compile: false

plugins:
  disable: []         # entry-point or distribution names of plugins not to load (also MOEDRIVE_DISABLE_PLUGINS)

checkpoint:
  monitor: val/l2_avg
  mode: min
  every_n_train_steps: null   # also save last.ckpt every N steps (resumable mid-epoch)

hydra:
  # Folders named from the overrides (moedrive/cli/run_config.py): a single run adds the overrides that can
  # change results to <experiment>_<dataset>; each sweep job is named by the experiment and the swept keys.
  run:
    dir: outputs/${command}/${moedrive_dirname:${run_name},${hydra.job.override_dirname}}
  sweep:
    dir: multirun/${command}/${data.dataset.name}
    subdir: ${moedrive_dirname:'experiment=${experiment_name}',${hydra.job.override_dirname}}
  job:
    name: moedrive      # log file moedrive.log, --help, SLURM job names
    chdir: false
  callbacks:
    ablation_table:
      _target_: moedrive.cli.callbacks.AblationTable
