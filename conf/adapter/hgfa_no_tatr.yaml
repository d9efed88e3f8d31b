# HGFA ablation, w/o TATR (Table 4): the residual FFN of every group is an identity.
# Same module as `+adapter=hgfa` with one switch off: python -m vg3s +vfm=vggt +adapter=hgfa_no_tatr
defaults:
  - hgfa
  - _self_
tatr: false
