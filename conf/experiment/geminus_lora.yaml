# @package _global_
# GEMINUS-LoRA: the shared planner is the Global Expert, each scene expert a rank-8 LoRA adapter on it.
# LoRA adapts one shared planner, so the join is shared too (model/join=shared): the adapters sit on the GRU
# decoder and heads, the router reads the 256-d join output. model/join=per_expert puts adapters on the join
# layers as well and routes on F (docs/ablations.md compares the two).
defaults:
  - override /model/router: dual_aware
  - override /model/experts: lora
  - override /model/join: shared
