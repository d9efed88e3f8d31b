# HGFA ablation, w/o GATF (Table 4): uniform weights 1/M over each group's layers instead of the adaptive MLP + softmax.
# Same module as `+adapter=hgfa` with one switch off: python -m vg3s +vfm=vggt +adapter=hgfa_no_gatf
defaults:
  - hgfa
  - _self_
gatf: false
