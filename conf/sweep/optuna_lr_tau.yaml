# @package _global_
# Optuna (hydra-optuna-sweeper) minimises the fit's monitored validation metric (checkpoint.monitor: val/l2_avg)
# over GEMINUS's learning rate and routing threshold tau. Each trial is one fit in its own folder; the sweep
# folder gets the ablation table (one row per trial) and Optuna's optimization_results.yaml (best_params,
# best_value):
#   moedrive fit -m +sweep=optuna_lr_tau experiment=geminus data=synthetic trainer.max_epochs=3
#   moedrive fit -m +sweep=optuna_lr_tau experiment=geminus data=synthetic hydra.sweeper.n_trials=20
defaults:
  - override /hydra/sweeper: optuna
hydra:
  sweeper:
    direction: minimize
    study_name: geminus_lr_tau
    n_trials: 6
    n_jobs: 1
    sampler:
      seed: 0
    params:
      optimizer.lr: tag(log, interval(1e-4, 1e-2))
      model.router.tau: interval(0.1, 0.9)
