# Vanilla MoE gate (Switch): top-1, load-balancing loss, output scaled by the gate value.
name: topk
num_experts: 5
k: 1
hidden: []
gate_scaling: value
name_prefix: expert_
balance_weight: 0.01    # weight of the Switch load-balancing loss (paper: 0.01)
