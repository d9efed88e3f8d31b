"""What every training loop of vg3s shares: the learning-rate schedule and the checkpoint files.

The occupancy training (:mod:`vg3s.engine.trainer`) and the VFM pretraining (:mod:`vg3s.vfm.pretrain`) both use
:mod:`vg3s.training.schedule` and :mod:`vg3s.training.checkpoint`. The package sits below the components: it
imports torch, numpy, :mod:`vg3s.errors` and :mod:`vg3s.fileio` only.
"""
