# @package _global_
# Demo scale: small VFM variants, fewer Gaussians, a coarser grid, small images and the
# built-in synthetic dataset; trains and evaluates end to end on a 2-core CPU in minutes.
# Plugin-level demo values (e.g. vfm.variant=tiny) come from each plugin's `scales["demo"]`.
scale:
  name: demo
data:
  image_size: [112, 224]
  grid:
    voxel_size: 1.0
train:
  epochs: 4
  warmup_iters: 20
  lr: 1.0e-3
  log_every: 5
