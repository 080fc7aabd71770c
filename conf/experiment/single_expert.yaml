# @package _global_
# SingleExpert-E2E: one TCP GRU decoder, no routing.
defaults:
  - override /model/router: single
  - override /model/experts: gru
