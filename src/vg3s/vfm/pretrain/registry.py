"""Every pretraining objective by name: the labelled ones (:mod:`vg3s.vfm.pretrain.objectives`) and the
self-supervised DINOv2 / DINOv3 ones (:mod:`vg3s.vfm.pretrain.ssl`), which build on the former's base class, so the
table lives above both."""

from __future__ import annotations

from typing import Any

from vg3s.interfaces import VFM
from vg3s.vfm.pretrain.objectives import EgoGeometryObjective, GeometryObjective, Objective, Supervised2DObjective
from vg3s.vfm.pretrain.ssl import DINOv2Objective, DINOv3Objective

__all__ = ["objectives", "make_objective"]


def objectives() -> dict[str, type[Objective]]:
    """Every objective by name."""
    return {o.name: o for o in (GeometryObjective, EgoGeometryObjective, DINOv2Objective, DINOv3Objective,
                                Supervised2DObjective)}


def make_objective(name: str, family: str, vfm: VFM, image_size: tuple[int, int], **options: Any) -> Objective:
    """The objective ``name`` with its heads built for ``vfm`` of ``family``; ``options`` are its settings."""
    table = objectives()
    if name not in table:
        raise ValueError(f"unknown pretraining objective {name!r}; choose one of {', '.join(table)}")
    cls = table[name]
    if family not in cls.families:
        raise ValueError(f"--objective {name} cannot train --vfm {family}; it trains {', '.join(cls.families)}")
    return cls(vfm, image_size, **options)
