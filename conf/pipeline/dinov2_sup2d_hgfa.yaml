# @package _global_
# The label-supervised 2D control (not a Table 2 row): the dinov2 VFM with its shipped supervised-2d weights (trained
# on per-pixel labels of the occupancy classes, docs/pretraining.md) and the HGFA adapter.
defaults:
  - /vfm: dinov2
  - /adapter: hgfa
vfm:
  weights: demo:supervised-2d
report:
  row_suffix: _sup2d   # its own Table 2 row, beside the family's
