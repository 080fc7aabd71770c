# @package _global_
# ScenarioMoE-E2E: five scene experts, scenario-aware routing.
defaults:
  - override /model/router: scenario_aware
  - override /model/experts: gru
  - override /model/join: per_expert   # the paper layout: each expert owns its join; the router reads F
