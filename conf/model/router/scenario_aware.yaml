name: scenario_aware
scenarios: [merging, overtaking, emergency_brake, give_way, traffic_sign]
hidden: [256]
train_routing: label    # label | router
