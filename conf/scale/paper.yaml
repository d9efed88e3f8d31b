# @package _global_
# Paper scale (VG3S, Implementation Details): nuScenes + SurroundOcc, official VFM sizes,
# J = 25,600 Gaussians, D = 128, 200 x 200 x 16 at 0.5 m, AdamW 2e-4 with a cosine schedule
# after a 500-iteration linear warm-up, weight decay 0.01, gradient clipping.
defaults:
  - override /data: nuscenes
scale:
  name: paper
