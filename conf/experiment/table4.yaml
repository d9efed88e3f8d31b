# @package _global_
# Table 4: full HGFA vs without GATF / TATR / LSFP on VGGT.
#   python -m vg3s --multirun +experiment=table4 [preset=paper]
#   ... seeds=3 (or seed=0,1,2): 3 seeds per row; the report compares each row with the full HGFA (Welch)
defaults:
  - /vfm: vggt
  - /adapter: hgfa
preset:
  schedule: table   # at preset=demo: 288 steps, one evaluation (TrainConfig.presets["demo/table"])
report:
  table: table4
  row: ${hydra:runtime.choices.adapter}
hydra:
  sweeper:
    params:
      adapter: hgfa,hgfa_no_gatf,hgfa_no_tatr,hgfa_no_lsfp
