# TCP / GEMINUS: ResNet-34, keeping the 1000-d fc output as the image feature.
name: timm
backbone: resnet34
pretrained: false     # no downloads: set weights_path to a local ImageNet file instead
weights_path: null
strip_prefix: ""
num_features: 1000
normalize: true
