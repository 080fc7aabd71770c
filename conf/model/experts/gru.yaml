# TCP's GRU waypoint decoder with value and feature heads, one per expert.
name: gru
hidden: 256
num_waypoints: 4
value_head: true
feature_head: true
feature_dim: 1536
value_hidden: 256
dropout: 0.5
