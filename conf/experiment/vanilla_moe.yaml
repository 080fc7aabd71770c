# @package _global_
# VanillaMoE-E2E: five GRU experts behind a learned top-1 gate (Switch balance loss).
defaults:
  - override /model/router: topk
  - override /model/experts: gru
  - override /model/join: per_expert   # the paper layout: each expert owns its join; the router reads F
