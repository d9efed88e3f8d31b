# @package _global_
# VG3S with the dinov3 VFM and the HGFA adapter (a Table 2 row).
defaults:
  - /vfm: dinov3
  - /adapter: hgfa
