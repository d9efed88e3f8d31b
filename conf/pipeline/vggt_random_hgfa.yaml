# @package _global_
# VGGT with random weights + HGFA: the mini-study's control row (the demo default loads shipped weights).
defaults:
  - /vfm: vggt
  - /adapter: hgfa
vfm:
  weights: random    # random on purpose (vg3s.weights.RANDOM): no "randomly initialised" warning
report:
  row_suffix: _random   # its own Table 2 row, beside the family's
