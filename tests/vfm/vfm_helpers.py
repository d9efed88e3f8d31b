"""Helpers shared by the VFM tests: the families, their small variants and official file layouts.

A uniquely named module (not conftest.py), so ``from vfm_helpers import ...`` works however pytest is
invoked: several conftest.py files would all be the module ``conftest``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import torch

from vg3s.system.precision import EmulatedBF16Warning
from vg3s.vfm import dggt, dinov2, dinov3, dvgt, vggt
from vg3s.vfm.loading import RandomInitWarning


@dataclass(frozen=True)
class Family:
    """One VFM family as the tests see it."""

    name: str
    build: Any  # build_<family>(variant, weights, frozen, compute_dtype)
    variants: dict
    official: str  # the official variant name
    kinds: int  # |B|: attention kinds concatenated per layer (1 for the DINO backbones)
    patch: int
    #: keys of unused official modules the full-model file carries (dropped on load)
    head_keys: tuple[str, ...]


FAMILIES = {
    "vggt": Family("vggt", vggt.build_vggt, vggt.VARIANTS, "vggt-1b", 2, 14,
                   ("camera_head.trunk.0.norm1.weight", "depth_head.norm.weight", "point_head.projects.0.weight",
                    "track_head.feature_extractor.norm.weight")),
    "dggt": Family("dggt", dggt.build_dggt, dggt.VARIANTS, "dggt", 2, 14,
                   ("camera_head.token_norm.weight", "gs_head.norm.weight", "instance_head.norm.weight",
                    "semantic_head.norm.weight", "sky_model.mlp.0.weight")),
    "dvgt": Family("dvgt", dvgt.build_dvgt, dvgt.VARIANTS, "dvgt-1", 3, 16,
                   ("ego_pose_head.trunk.0.norm1.weight", "point_head.norm.weight")),
    "dinov2": Family("dinov2", dinov2.build_dinov2, dinov2.VARIANTS, "vitl14_reg", 1, 14, ()),
    "dinov3": Family("dinov3", dinov3.build_dinov3, dinov3.VARIANTS, "vitl16", 1, 16, ("local_cls_norm.weight",)),
}


def build(family: Family, variant: str = "small", **kw: Any) -> torch.nn.Module:
    """``family.build`` without the random-init and emulated-bf16 warnings (each asserted in its own test)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomInitWarning)
        warnings.simplefilter("ignore", EmulatedBF16Warning)
        return family.build(variant=variant, **kw)


def images_for(family: Family, t: int = 1, s: int = 2, grid: tuple[int, int] = (2, 4), seed: int = 0) -> torch.Tensor:
    """Random images ``[1, T, S, 3, h*p, w*p]`` in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    h, w = grid
    return torch.rand(1, t, s, 3, h * family.patch, w * family.patch, generator=g)


def official_state(model: torch.nn.Module, family: Family) -> dict[str, torch.Tensor]:
    """The encoder's weights as the official full-model file lays them out: prefix and unused heads included."""
    prefix = model.layout.prefix
    state = {prefix + k: v.float().clone() for k, v in model.encoder.state_dict().items()}
    for k in family.head_keys:
        state[k] = torch.randn(8)
    return state


def interrupted(fn: Any, at_call: int) -> Any:
    """``fn`` that raises ``KeyboardInterrupt`` (a Ctrl-C) on its ``at_call``-th call instead of running."""
    calls = {"n": 0}

    def wrapper(*a: Any, **kw: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == at_call:
            raise KeyboardInterrupt
        return fn(*a, **kw)

    return wrapper
