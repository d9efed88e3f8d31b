# @package _global_
# VGGT with random weights + HGFA: the mini-study's control row (the demo default loads shipped weights).
defaults:
  - /vfm: vggt
  - /adapter: hgfa
vfm:
  weights: null
