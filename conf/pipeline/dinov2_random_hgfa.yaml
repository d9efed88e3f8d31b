# @package _global_
# DINOv2 with random weights + HGFA: the 2D architecture's random-init control (Table 2 with controls), beside
# vggt_random_hgfa for the 3D one.
defaults:
  - /vfm: dinov2
  - /adapter: hgfa
vfm:
  weights: random    # random on purpose (vg3s.weights.RANDOM): no "randomly initialised" warning
report:
  row_suffix: _random   # its own Table 2 row, beside the family's
