# GEMINUS: U(x) = H(p)/log N >= tau -> Global Expert, else the argmax scene expert.
name: dual_aware
scenarios: [merging, overtaking, emergency_brake, give_way, traffic_sign]
hidden: [256]
tau: 0.5
global_name: global
train_routing: label
