# HGFA ablation, w/o LSFP (Table 4): bilinear interpolation to the tau_k scales plus a linear projection to D.
# Same module as `+adapter=hgfa` with one switch off: python -m vg3s +vfm=vggt +adapter=hgfa_no_lsfp
defaults:
  - hgfa
  - _self_
lsfp: false
