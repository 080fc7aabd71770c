name: scenario_aware
scenarios: [merging, overtaking, emergency_brake, give_way, traffic_sign]
hidden: [256]
train_routing: label    # label | router
scenario_weight: 1.0    # weight of the scenario cross-entropy (paper: 1.0)
