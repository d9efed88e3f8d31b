# @package _global_
# VG3S with the dggt VFM and the HGFA adapter (a Table 2 row).
defaults:
  - /vfm: dggt
  - /adapter: hgfa
