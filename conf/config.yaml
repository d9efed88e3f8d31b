# vg3s app config. Choose a VFM and an adapter on the command line:
#   python -m vg3s +vfm=vggt +adapter=hgfa            (demo scale, synthetic data)
#   python -m vg3s +vfm=dvgt +adapter=hgfa scale=paper (paper scale, nuScenes)
# `python -m vg3s plugins` lists every installed VFM / adapter.
defaults:
  - _self_
  - decoder: gaussianformer2
  - data: synthetic
  - scale: demo

task: train            # train | eval | predict
seed: 0
device: auto           # auto | cpu | cuda | cuda:N
ckpt: null             # checkpoint to evaluate / predict with (task=eval|predict)
resume: null           # checkpoint (or run dir) to continue training from

model:
  dim: 128             # D: adapter output / decoder width
  splat:
    scale_multiplier: 4.0
  loss:
    ce_weight: 10.0
    lovasz_weight: 1.0
    depth_weight: 1.0  # pixel depth-distribution loss of the lifter (reference MultiLoss)

train:
  epochs: 20
  max_steps: null      # overrides epochs when set
  batch_size: 1
  lr: 2.0e-4
  weight_decay: 0.01
  warmup_iters: 500
  warmup_start_lr: 1.0e-6
  min_lr_ratio: 0.1
  grad_clip: 35.0
  precision: fp32      # fp32 | bf16 (autocast for the trainable parts)
  nan_policy: stop     # stop | skip
  log_every: 10
  eval_every: null     # steps; null = at the end of every epoch
  ckpt_every: null     # steps; null = at the end of every epoch
  num_workers: 0

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  job:
    chdir: false
