# @package _global_
# Table 3: HGFA vs the DPT head ("w/o HGFA") on VGGT.
#   python -m vg3s --multirun +experiment=table3 [preset=paper]
#   ... seeds=3 (or seed=0,1,2): 3 seeds per row; the report compares each row with HGFA (Welch)
defaults:
  - /vfm: vggt
  - /adapter: hgfa
preset:
  schedule: table   # at preset=demo: 288 steps, one evaluation (TrainConfig.presets["demo/table"])
report:
  table: table3
  row: ${hydra:runtime.choices.adapter}
hydra:
  sweeper:
    params:
      adapter: hgfa,dpt
