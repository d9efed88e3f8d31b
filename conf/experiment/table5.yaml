# @package _global_
# Table 5: number of GATF groups K on VGGT (per-group lists follow the documented schedule rule).
#   python -m vg3s --multirun +experiment=table5 [preset=paper]
#   ... seeds=3 (or seed=0,1,2): 3 seeds per row; the report compares each row with K = 4 (Welch)
defaults:
  - /vfm: vggt
  - /adapter: hgfa
preset:
  schedule: table   # at preset=demo: 288 steps, one evaluation (TrainConfig.presets["demo/table"])
report:
  table: table5
  row: K=${adapter.groups}
hydra:
  sweeper:
    params:
      adapter.groups: 1,3,4,6
