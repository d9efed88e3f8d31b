# @package _global_
# VG3S with the dvgt VFM and the HGFA adapter (a Table 2 row).
defaults:
  - /vfm: dvgt
  - /adapter: hgfa
