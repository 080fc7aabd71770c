# @package _global_
# VanillaMoE-E2E: five GRU experts behind a learned top-1 gate (Switch balance loss).
defaults:
  - override /model/router: topk
  - override /model/experts: gru
