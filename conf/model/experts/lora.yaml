# One shared GRU decoder (the Global Expert when the router has one) + rank-r LoRA adapters per expert.
name: lora
hidden: 256
num_waypoints: 4
value_head: true
feature_head: true
feature_dim: 1536
value_hidden: 256
dropout: 0.5
rank: 8
alpha: 16.0
base_expert: global
