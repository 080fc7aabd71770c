# @package model
# The paper layout (GEMINUS III.B, the default): every expert is a whole trajectory planner with its own join MLP
# (F 1128 -> 512 -> 512 -> 256), GRU decoder and heads; the router reads F.
join: []
experts:
  join: [512, 512, 256]
