name: single
expert_name: global
