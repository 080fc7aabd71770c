# TCP / GEMINUS: ImageNet-pretrained ResNet-34 (torchvision's weights, as TCP), keeping the 1000-d fc output as
# the image feature. Offline, give a local copy: model.image_encoder.weights_path=/path/resnet34.pth (a
# torchvision or timm state dict); model.image_encoder.pretrained=false trains from scratch.
name: timm
backbone: resnet34.tv_in1k
pretrained: true
weights_path: null
strip_prefix: ""
num_features: 1000
normalize: true
