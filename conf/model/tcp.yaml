# TCP's trajectory branch (ResNet-34 on 256x900, measurement encoder, join to 256) with a routed expert bank.
# model/join picks where the join MLP lives: per_expert (the paper layout) or shared (see docs/ablations.md).
defaults:
  - image_encoder: resnet34
  - measurement_encoder: tcp_measurement
  - router: dual_aware
  - experts: gru
  - join: per_expert

speed_head: [256, 256]
speed_dropout: 0.5
# Start from a SingleExpert checkpoint (moedrive convert tcp's): encoders, speed head and every expert from it,
# the router fresh (docs/ablations.md, "Start an MoE from TCP"). null: from scratch / ImageNet.
init_from: null
