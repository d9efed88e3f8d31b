"""Data: the dataset plugins' configs and label sets, synthetic scenes, the dataset loaders.

Each on-disk layout is a package of :mod:`vg3s.data.formats` (labels, reader, writer, config); the modules here
are what the formats share (the item contract and image pipeline, files, geometry, rays, the synthetic world).

Torch-free modules (``configs``, ``labels``) are imported eagerly; the loaders and builders (which import torch)
are resolved on first attribute access, so ``import vg3s.data.configs`` stays light.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from .configs import DataConfig, GridConfig, SyntheticConfig
from .labels import LabelSpec

__all__ = [
    "DataConfig", "GridConfig", "SyntheticConfig", "LabelSpec",
    "build_datasets", "collate_batch", "OccupancyDataset", "native_image_size", "voxel_grid",
]

_LAZY = {"build_datasets": "builder", "native_image_size": "roots", "voxel_grid": "roots",
         "collate_batch": "multiview", "OccupancyDataset": "formats.nuscenes.reader"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
