# @package _global_
# GEMINUS-LoRA: the shared decoder is the Global Expert, each scene expert a LoRA adapter on it.
defaults:
  - override /model/router: dual_aware
  - override /model/experts: lora
