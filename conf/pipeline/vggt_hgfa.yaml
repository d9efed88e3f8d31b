# @package _global_
# VG3S with the vggt VFM and the HGFA adapter (a Table 2 row).
defaults:
  - /vfm: vggt
  - /adapter: hgfa
