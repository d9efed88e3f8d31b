hydra:
  run:
    dir: ${vg3s_run_dir:${run_name},outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}}
  sweep:
    dir: multirun/table4-demo
    subdir: ${hydra.job.num}
  launcher:
    _target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
    n_jobs: 2
    backend: null
    prefer: processes
    require: null
    verbose: 0
    timeout: null
    pre_dispatch: 2*n_jobs
    batch_size: auto
    temp_folder: null
    max_nbytes: null
    mmap_mode: r
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params:
      adapter: hgfa,hgfa_no_gatf,hgfa_no_tatr,hgfa_no_lsfp
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks:
    report:
      _target_: vg3s.report.callback.ReportCallback
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.sweep.dir=multirun/table4-demo
    - hydra.mode=MULTIRUN
    task:
    - +experiment=table4
    - seed=0,1,2
    - +launcher=joblib
    - vfm_cache.enabled=true
    - vfm_cache.dir=outputs/token-cache
    - vfm_cache.max_gb=16
    - adapter=hgfa,hgfa_no_gatf,hgfa_no_tatr,hgfa_no_lsfp
  job:
    name: vg3s
    chdir: false
    override_dirname: +experiment=table4,+launcher=joblib,adapter=hgfa,hgfa_no_gatf,hgfa_no_tatr,hgfa_no_lsfp,seed=0,1,2,vfm_cache.dir=outputs/token-cache,vfm_cache.enabled=true,vfm_cache.max_gb=16
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/sweep
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/sweep/conf
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      launcher: joblib
      experiment: table4
      adapter: hgfa
      vfm: vggt
      preset: demo
      data: synthetic
      decoder: gaussianformer2
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: joblib
      hydra/output: default
  verbose: false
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
  table: table4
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
