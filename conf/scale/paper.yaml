# @package _global_
# Paper scale (VG3S, Implementation Details): nuScenes + SurroundOcc labels, official VFM sizes,
# J = 25,600 Gaussians, D = 128, 200 x 200 x 16 at 0.5 m, AdamW with a cosine schedule after a
# 500-iteration linear warm-up to 2e-4, weight decay 0.01, gradient clipping, image resize (to the
# VFM's preferred size) + photometric distortion. Plugin sizes are each config class's defaults (the
# paper's); the train values below restate conf/config.yaml's defaults so this file reads as the recipe.
#   python -m vg3s +vfm=dvgt +adapter=hgfa scale=paper data.root=/path/to/nuscenes
defaults:
  - override /data: nuscenes
scale:
  name: paper
data:
  image_size: null     # VFM.preferred_image_size((900, 1600)): 294 x 518 for VGGT, 288 x 512 for DVGT
  photometric: true
  grid:
    voxel_size: 0.5    # 200 x 200 x 16
train:
  epochs: 20           # reference GaussianFormer-2 schedule (the paper does not state it)
  batch_size: 1        # per GPU, as the reference
  lr: 2.0e-4
  weight_decay: 0.01
  warmup_iters: 500
  warmup_start_lr: 1.0e-6
  min_lr_ratio: 0.1
  grad_clip: 35.0
  log_every: 50
