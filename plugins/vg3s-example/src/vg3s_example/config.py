"""Config dataclasses named by this package's entry points (the dataset's is in its folder, :mod:`.coarse`).

This module must stay light (no torch import): vg3s imports it to list and compose
plugins; the model module named by ``_target_`` is imported only when the plugin is built.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from .coarse.config import CoarseSyntheticDataConfig
from .coarse.labels import COARSE_LABELS

__all__ = ["ExampleViTConfig", "ExamplePyramidConfig", "CoarseSyntheticDataConfig", "COARSE_LABELS"]


@dataclass
class ExampleViTConfig:
    """A small plain ViT returning every block's patch tokens."""

    _target_: str = "vg3s_example.model.ExampleViT"
    dim: int = 192
    depth: int = 6
    heads: int = 3
    patch_size: int = 16
    frozen: bool = True
    compute_dtype: str = "auto"
    # what `preset=demo` substitutes for the defaults above
    presets: ClassVar[dict[str, dict[str, Any]]] = {"demo": {"dim": 48, "depth": 4}}


@dataclass
class ExamplePyramidConfig:
    """Averages consecutive layer groups and resamples them into a pyramid."""

    _target_: str = "vg3s_example.model.ExamplePyramid"
    levels: int = 4
