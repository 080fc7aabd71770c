# @package _global_
# The paper's ablation (Table III) as one multirun:  moedrive fit -m +ablation=paper data=synthetic
hydra:
  sweeper:
    params:
      experiment: single_expert,vanilla_moe,scenario_moe,geminus
