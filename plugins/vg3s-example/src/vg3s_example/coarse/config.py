"""The config of ``data=example_coarse`` (torch-free: vg3s imports it to list and compose plugins)."""

from __future__ import annotations

from dataclasses import dataclass

from vg3s.data.datasets import SyntheticDataConfig
from vg3s.data.labels import LabelSpec

from .labels import COARSE_LABELS

__all__ = ["CoarseSyntheticDataConfig"]


@dataclass
class CoarseSyntheticDataConfig(SyntheticDataConfig):
    """``data=example_coarse``: vg3s's synthetic scenes with a coarse label set (ground, object, structure, empty).

    A dataset plugin is a :class:`vg3s.data.configs.DataConfig` subclass: its fields are the settings, ``_target_``
    names the builder (``build(cfg, image_size=..., seed=...) -> (train, val)``), :meth:`label_spec` says what the
    labels mean and :meth:`conformance_config` gives ``vg3s.testing.check_dataset`` a small instance. The synthetic
    root is generated on first use, as ``data=synthetic``'s (``generates_missing_root``, inherited).
    """

    _target_: str = "vg3s_example.coarse.reader.build_coarse"
    name: str = "example_coarse"

    def label_spec(self) -> LabelSpec:
        return COARSE_LABELS
