# @package _global_
# GEMINUS: Global Expert + five scene experts, dual-aware routing (tau = 0.5).
defaults:
  - override /model/router: dual_aware
  - override /model/experts: gru
  - override /model/join: per_expert   # the paper layout: each expert owns its join; the router reads F
