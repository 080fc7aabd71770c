# A small timm backbone for CPU runs (synthetic data, the embedded simulator).
name: timm
backbone: test_resnet
pretrained: false
weights_path: null
strip_prefix: ""
num_features: 256
normalize: true
