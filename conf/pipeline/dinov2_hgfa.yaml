# @package _global_
# VG3S with the dinov2 VFM and the HGFA adapter (a Table 2 row).
defaults:
  - /vfm: dinov2
  - /adapter: hgfa
