# @package _global_
# Table 1: the main result with per-class IoU (DVGT + HGFA).
#   python -m vg3s --multirun +experiment=table1 [preset=paper]
defaults:
  - /vfm: dvgt
  - /adapter: hgfa
report:
  table: table1
  row: dvgt
