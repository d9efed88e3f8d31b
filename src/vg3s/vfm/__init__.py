"""Frozen vision-foundation-model plugins (VGGT, DGGT, DVGT, DINOv2, DINOv3) and the ResNet baseline.

Import :mod:`vg3s.vfm.configs` for the torch-free config dataclasses; the model
modules are imported only when a VFM is built.
"""
