"""Adapter plugins: VFM tokens -> multi-scale feature pyramid (HGFA, DPT, FPN).

Import :mod:`vg3s.adapters.configs` for the torch-free config dataclasses.
"""
