"""What a data config resolves to before its datasets are built: the root, the label grid, the native image size."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vg3s.interfaces import VoxelGrid

from .configs import DataConfig, to_data_config

__all__ = ["voxel_grid", "native_image_size", "dataset_root"]


def voxel_grid(cfg: DataConfig | Any) -> VoxelGrid:
    """The label :class:`VoxelGrid` of a data config."""
    g = to_data_config(cfg).grid
    return VoxelGrid(tuple(float(x) for x in g.pc_range), float(g.voxel_size))


def native_image_size(cfg: DataConfig | Any) -> tuple[int, int]:
    """``(H, W)`` of the images on disk, for ``VFM.preferred_image_size`` when ``data.image_size`` is null."""
    return to_data_config(cfg).native_size


def dataset_root(cfg: DataConfig | Any, show_progress: bool = True) -> Path:
    """The dataset root: generated on first use for a ``generates_missing_root`` config (the synthetic data),
    else the checked root."""
    cfg = to_data_config(cfg)
    if cfg.generates_missing_root:
        return Path(cfg.generate_root(show_progress))
    return Path(cfg.require_root())
