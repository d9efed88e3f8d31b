# @package _global_
# Jobs one after another in this process (Hydra's default launcher).
defaults:
  - override /hydra/launcher: basic
