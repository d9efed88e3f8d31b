# @package _global_
# The GaussianFormer-2 baseline row of Table 2: trainable ResNet-101 + FPN neck.
defaults:
  - /vfm: resnet101
  - /adapter: fpn
