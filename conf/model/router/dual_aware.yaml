# GEMINUS: U(x) = H(p)/log N >= tau -> Global Expert, else the argmax scene expert.
name: dual_aware
scenarios: [merging, overtaking, emergency_brake, give_way, traffic_sign]
hidden: [256]
tau: 0.5              # >= 0; 0: always the Global Expert, > 1: never
global_name: global
train_routing: label
scenario_weight: 1.0    # weight of the scenario cross-entropy (paper: 1.0)
