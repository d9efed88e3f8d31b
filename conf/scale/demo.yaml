# @package _global_
# Demo scale: small VFM variants, fewer Gaussians, a near-field grid, small images and the built-in
# synthetic dataset; trains and evaluates end to end on a 2-core CPU in about 10 minutes, data
# generation included. Plugin-level demo values (vfm.variant=tiny, decoder.num_gaussians=1600, narrow
# HGFA widths) come from each config class's `scales["demo"]`; this file sets the app-level ones.
scale:
  name: demo
data:
  image_size: [112, 224]
  grid:
    # 48 x 48 x 8 voxels of 1 m around the ego car: the part of the scene the 112 x 224 cameras resolve
    # (the synthetic generator needs at least +-18 m); the paper's range is +-50 m at 0.5 m
    pc_range: [-24.0, -24.0, -5.0, 24.0, 24.0, 3.0]
    voxel_size: 1.0
train:
  epochs: 6            # 96 training samples (24 scenes) -> 576 steps: ~8 min on 2 idle cores with data generation
  lr: 2.0e-3           # a short run: higher peak than the paper's 2e-4, same warm-up + cosine shape
  warmup_iters: 30
  eval_every: 192      # every 2 epochs (and at the end)
  ckpt_every: 192
  log_every: 10
