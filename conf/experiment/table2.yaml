# @package _global_
# Table 2: generalization across VFMs (the ResNet-101 + FPN baseline, then each VFM with HGFA).
#   python -m vg3s --multirun +experiment=table2 [preset=paper]
#   ... seeds=3 (or seed=0,1,2): 3 seeds per row; the report compares each row with the ResNet-101 baseline row (Welch)
defaults:
  - /pipeline: vggt_hgfa
preset:
  schedule: table   # at preset=demo: 288 steps, one evaluation (TrainConfig.presets["demo/table"])
report:
  table: table2
  row: ${hydra:runtime.choices.vfm}${report.row_suffix}   # a control pipeline adds _random / _sup2d
hydra:
  sweeper:
    params:
      pipeline: gaussianformer2,dinov2_hgfa,vggt_hgfa,dggt_hgfa,dinov3_hgfa,dvgt_hgfa
