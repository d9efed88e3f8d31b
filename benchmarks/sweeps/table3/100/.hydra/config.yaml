task: train
seed: 0
device: auto
ckpt: null
resume: null
run_name: null
run_dir: null
retain_freed_memory: true
preset:
  name: demo
  schedule: table
model:
  dim: ${decoder.dim}
  splat:
    scale_multiplier: 4.0
  loss:
    ce_weight: 10.0
    lovasz_weight: 1.0
kernels:
  backend: auto
  check_finite_every: 100
vfm_cache:
  enabled: true
  dir: outputs/token-cache
  max_gb: 16.0
train:
  epochs: ${vg3s_preset:vg3s.engine.configs.TrainConfig,epochs}
  max_steps: null
  stop_after: null
  batch_size: 1
  lr: ${vg3s_preset:vg3s.engine.configs.TrainConfig,lr}
  vfm_lr_mult: 0.1
  weight_decay: 0.01
  warmup_iters: ${vg3s_preset:vg3s.engine.configs.TrainConfig,warmup_iters}
  warmup_start_lr: 1.0e-06
  min_lr_ratio: 0.1
  grad_clip: 35.0
  precision: float32
  compile: false
  nan_policy: stop
  log_every: ${vg3s_preset:vg3s.engine.configs.TrainConfig,log_every}
  sync_every: 10
  eval_every: ${vg3s_preset:vg3s.engine.configs.TrainConfig,eval_every}
  ckpt_every: ${vg3s_preset:vg3s.engine.configs.TrainConfig,ckpt_every}
  ckpt_every_minutes: null
  keep_last: 1
  tensorboard: true
eval:
  batch_size: 1
  baselines: true
predict:
  num_samples: 4
  pictures: true
  ply: true
  viewer: true
  min_opacity: 0.0
report:
  table: table3
  row: ${hydra:runtime.choices.adapter}
  reference: null
  row_suffix: ''
vfm:
  weights: ${vg3s_preset:vg3s.vfm.configs.VGGTConfig,weights}
  frozen: true
  compute_dtype: auto
  grad_checkpoint: false
  _target_: vg3s.vfm.vggt.build_vggt
  variant: ${vg3s_preset:vg3s.vfm.configs.VGGTConfig,variant}
adapter:
  _target_: vg3s.adapters.hgfa.build_hgfa
  groups: 4
  rho: null
  hidden_dims: null
  taus: null
  rho_schedule:
  - 4.0
  - 3.0
  - 2.0
  - 1.5
  hidden_dims_schedule: ${vg3s_preset:vg3s.adapters.configs.HGFAConfig,hidden_dims_schedule}
  taus_schedule:
  - 4.0
  - 2.0
  - 1.0
  - 0.5
  gatf: true
  tatr: true
  lsfp: true
  gatf_hidden_ratio: 0.25
  se_reduction: 16
  dw_kernel: 3
  dropout: 0.1
decoder:
  _target_: vg3s.occupancy.decoder.build_decoder
  num_gaussians: ${vg3s_preset:vg3s.occupancy.configs.DecoderConfig,num_gaussians}
  num_random: ${vg3s_preset:vg3s.occupancy.configs.DecoderConfig,num_random}
  init: distribution
  dim: ${vg3s_preset:vg3s.occupancy.configs.DecoderConfig,dim}
  num_blocks: 4
  num_groups: 4
  num_levels: null
  num_classes: null
  num_learnable_points: 6
  fixed_point_offset: 0.45
  learnable_point_scale: 6.0
  attn_drop: 0.15
  ffn_dim: ${vg3s_preset:vg3s.occupancy.configs.DecoderConfig,ffn_dim}
  ffn_dropout: 0.1
  scale_range:
  - 0.01
  - 1.8
  unit_xyz:
  - 4.0
  - 4.0
  - 1.0
  spconv_voxel_size: 1.0
  spconv_kernel_size: 5
  spconv_layers: 3
  depth_bins: 128
  depth_range:
  - 1.0
  - 72.0
  depth_level: null
  depth_detach: false
  jitter_std: 0.1
  fps_subsets: 1
  depth_loss_weight: 1.0
  compute_dtype: float32
  grad_checkpoint: false
data:
  _target_: vg3s.data.builder.build_nuscenes
  name: synthetic
  root: null
  image_size: ${vg3s_preset:vg3s.data.formats.nuscenes.config.SyntheticDataConfig,image_size}
  grid:
    pc_range: ${vg3s_preset:vg3s.data.configs.SurroundOccGridConfig,pc_range}
    voxel_size: ${vg3s_preset:vg3s.data.configs.SurroundOccGridConfig,voxel_size}
  photometric: true
  flip: false
  num_frames: 1
  num_workers: 0
  train_info: nuscenes_infos_train_sweeps_occ.pkl
  val_info: nuscenes_infos_val_sweeps_occ.pkl
  occ_dir: surroundocc/samples
  synthetic:
    num_train: 96
    num_val: 24
    frames_per_scene: 4
    seed: 0
    native_size:
    - 144
    - 256
    cache_dir: ~/.cache/vg3s/synthetic
