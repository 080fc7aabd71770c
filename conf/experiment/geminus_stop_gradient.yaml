# @package _global_
# Ablation of GEMINUS (docs/study.md, "The Global Expert's gap"): the scenario classifier reads the shared
# feature detached, so the scenario cross-entropy trains the router only and the image/measurement encoders
# learn from the waypoint losses alone. Everything else is GEMINUS.
defaults:
  - geminus

model:
  router:
    detach_input: true
