# vg3s app config. Choose a VFM and an adapter on the command line:
#   python -m vg3s +vfm=vggt +adapter=hgfa              (demo preset: CPU sizes, synthetic data)
#   python -m vg3s +vfm=dvgt +adapter=hgfa preset=paper (the paper's settings, nuScenes)
# Every key, its type, its default (the paper's setting) and its demo-preset value live in a config dataclass:
# vg3s_app is vg3s.engine.configs.AppConfig (task, seed, train, eval, ...), the groups below are
# vg3s.occupancy.configs.DecoderConfig and vg3s.data.configs.*DataConfig, and +vfm= / +adapter= are the plugins'
# own classes (`python -m vg3s plugins`). docs/engine.md lists every key; `--cfg job` prints the composed config.
defaults:
  - vg3s_app
  - _self_
  - decoder: gaussianformer2
  - data: synthetic
  - preset: demo

hydra:
  run:
    dir: ${vg3s_run_dir:${run_name},outputs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  job:
    name: vg3s         # Hydra's log file is <run dir>/vg3s.log
    chdir: false
  # every multirun ends with its report (SWEEP_DIR/table.md, .csv, .png): a preset's sweep as its paper table, any
  # other sweep with one row per combination of the overrides that differ between its jobs (seeds aggregated)
  callbacks:
    report:
      _target_: vg3s.report.callback.ReportCallback
