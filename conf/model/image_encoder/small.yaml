# A small timm backbone for CPU runs (synthetic data, the embedded simulator).
defaults:
  - timm
  - _self_
name: timm
backbone: test_resnet
num_features: 256
