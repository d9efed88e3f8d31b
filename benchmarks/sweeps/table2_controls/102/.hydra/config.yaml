adapter:
  _target_: vg3s.adapters.hgfa.build_hgfa
  dropout: 0.1
  dw_kernel: 3
  gatf: true
  gatf_hidden_ratio: 0.25
  groups: 4
  hidden_dims: null
  hidden_dims_schedule: ${vg3s_preset:vg3s.adapters.configs.HGFAConfig,hidden_dims_schedule}
  lsfp: true
  rho: null
  rho_schedule:
  - 4.0
  - 3.0
  - 2.0
  - 1.5
  se_reduction: 16
  tatr: true
  taus: null
  taus_schedule:
  - 4.0
  - 2.0
  - 1.0
  - 0.5
ckpt: null
data:
  _target_: vg3s.data.builder.build_nuscenes
  flip: false
  grid:
    pc_range: ${vg3s_preset:vg3s.data.configs.SurroundOccGridConfig,pc_range}
    voxel_size: ${vg3s_preset:vg3s.data.configs.SurroundOccGridConfig,voxel_size}
  image_size: ${vg3s_preset:vg3s.data.datasets.SyntheticDataConfig,image_size}
  name: synthetic
  num_frames: 1
  num_workers: 0
  occ_dir: surroundocc/samples
  photometric: true
  root: null
  synthetic:
    cache_dir: ~/.cache/vg3s/synthetic
    frames_per_scene: 4
    native_size:
    - 144
    - 256
    num_train: 96
    num_val: 24
    seed: 0
  train_info: nuscenes_infos_train_sweeps_occ.pkl
  val_info: nuscenes_infos_val_sweeps_occ.pkl
decoder:
  _target_: vg3s.occupancy.decoder.build_decoder
  attn_drop: 0.15
  compute_dtype: float32
  depth_bins: 128
  depth_detach: false
  depth_level: null
  depth_loss_weight: 1.0
  depth_range:
  - 1.0
  - 72.0
  dim: ${vg3s_preset:vg3s.occupancy.configs.DecoderConfig,dim}
  ffn_dim: ${vg3s_preset:vg3s.occupancy.configs.DecoderConfig,ffn_dim}
  ffn_dropout: 0.1
  fixed_point_offset: 0.45
  fps_subsets: 1
  grad_checkpoint: false
  init: distribution
  jitter_std: 0.1
  learnable_point_scale: 6.0
  num_blocks: 4
  num_classes: null
  num_gaussians: ${vg3s_preset:vg3s.occupancy.configs.DecoderConfig,num_gaussians}
  num_groups: 4
  num_learnable_points: 6
  num_levels: null
  num_random: ${vg3s_preset:vg3s.occupancy.configs.DecoderConfig,num_random}
  scale_range:
  - 0.01
  - 1.8
  spconv_kernel_size: 5
  spconv_layers: 3
  spconv_voxel_size: 1.0
  unit_xyz:
  - 4.0
  - 4.0
  - 1.0
device: auto
eval:
  baselines: true
  batch_size: 1
kernels:
  backend: auto
  check_finite_every: 100
model:
  dim: ${decoder.dim}
  loss:
    ce_weight: 10.0
    lovasz_weight: 1.0
  splat:
    scale_multiplier: 4.0
predict:
  min_opacity: 0.0
  num_samples: 4
  pictures: true
  ply: true
  viewer: true
preset:
  name: demo
  schedule: table
report:
  reference: null
  row: vggt
  row_suffix: ''
  table: table2
resume: null
retain_freed_memory: true
run_dir: null
run_name: null
seed: 2
task: train
train:
  batch_size: 1
  ckpt_every: ${vg3s_preset:vg3s.engine.configs.TrainConfig,ckpt_every}
  ckpt_every_minutes: null
  compile: false
  epochs: ${vg3s_preset:vg3s.engine.configs.TrainConfig,epochs}
  eval_every: ${vg3s_preset:vg3s.engine.configs.TrainConfig,eval_every}
  grad_clip: 35.0
  keep_last: 1
  log_every: ${vg3s_preset:vg3s.engine.configs.TrainConfig,log_every}
  lr: ${vg3s_preset:vg3s.engine.configs.TrainConfig,lr}
  max_steps: null
  min_lr_ratio: 0.1
  nan_policy: stop
  precision: float32
  stop_after: null
  sync_every: 10
  tensorboard: true
  vfm_lr_mult: 0.1
  warmup_iters: ${vg3s_preset:vg3s.engine.configs.TrainConfig,warmup_iters}
  warmup_start_lr: 1.0e-06
  weight_decay: 0.01
vfm:
  _target_: vg3s.vfm.vggt.build_vggt
  compute_dtype: auto
  frozen: true
  grad_checkpoint: false
  variant: ${vg3s_preset:vg3s.vfm.configs.VGGTConfig,variant}
  weights: ${vg3s_preset:vg3s.vfm.configs.VGGTConfig,weights}
vfm_cache:
  dir: outputs/token-cache
  enabled: true
  max_gb: 16.0
