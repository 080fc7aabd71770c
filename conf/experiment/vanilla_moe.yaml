# @package _global_
# VanillaMoE-E2E: five GRU experts behind a learned top-1 gate (Switch balance loss).
defaults:
  - override /model/router: topk
  - override /model/experts: gru
  - override /model/join: per_expert   # the paper layout: each expert owns its join; the router reads F

model:
  router:
    # The gate reads the shared feature standardised per feature: on raw features (nearly parallel across frames)
    # the linear Switch gate sends 85-100% of the frames to one expert from the first step and the study's
    # VanillaMoE collapsed onto one expert on every seed (docs/study.md, "Why VanillaMoE's gate collapses").
    input_norm: batch
