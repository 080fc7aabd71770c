# @package _global_
# Ablation of GEMINUS (docs/study.md, "The Global Expert's gap"): the scenario cross-entropy weighted 0. The
# scene experts still train on their subsets' samples (label routing), but the router learns nothing, so at
# inference U(x) is near 1 and the Global Expert drives almost every frame: the Global Expert as GEMINUS trains
# it, without the router's loss on the shared encoder.
defaults:
  - geminus

model:
  router:
    scenario_weight: 0.0
