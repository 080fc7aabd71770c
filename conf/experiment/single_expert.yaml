# @package _global_
# SingleExpert-E2E: one TCP GRU decoder, no routing.
defaults:
  - override /model/router: single
  - override /model/experts: gru
  - override /model/join: per_expert   # the paper layout: each expert owns its join; the router reads F
