# TCP / GEMINUS: ImageNet-pretrained ResNet-34 (torchvision's weights, as TCP), keeping the 1000-d fc output as
# the image feature. Offline, give a local copy: model.image_encoder.weights_path=/path/resnet34.pth (a
# torchvision or timm state dict); model.image_encoder.pretrained=false trains from scratch.
defaults:
  - timm
  - _self_
name: timm
backbone: resnet34.tv_in1k
pretrained: true
