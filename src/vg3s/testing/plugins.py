"""A plugin's config as its tests build it."""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

from vg3s.registry import load_config_class

__all__ = ["plugin_config"]


def plugin_config(group: str, name: str, preset: str = "demo", **overrides: Any) -> dict[str, Any]:
    """The plugin's config as a plain dict: dataclass defaults, then ``presets[preset]``, then ``overrides``."""
    cls = load_config_class(group, name)
    cfg = {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)}
    cfg.update(copy.deepcopy(getattr(cls, "presets", {}).get(preset, {})))
    cfg.update(overrides)
    return cfg
