"""The coarse label set (ground, object, structure, empty) and the SurroundOcc -> coarse lookup."""

from __future__ import annotations

import numpy as np

from vg3s.data.formats.nuscenes.labels import SURROUNDOCC_LABELS
from vg3s.data.labels import IGNORE_INDEX, LabelSpec

__all__ = ["COARSE_LABELS", "COARSE_OF"]

#: label ids of the coarse label set: three classes, empty last (vg3s's convention), 255 ignored
COARSE_LABELS = LabelSpec(
    name="example-coarse",
    class_names=("ground", "object", "structure", "empty"),
    colors=((255, 0, 255), (0, 150, 245), (0, 175, 0), (255, 255, 255)),
    camera_names=SURROUNDOCC_LABELS.camera_names,
)

_GROUPS = {"ground": ("driveable_surface", "other_flat", "sidewalk", "terrain"),
           "structure": ("manmade", "vegetation")}


def _lut() -> np.ndarray:
    """SurroundOcc label -> coarse label: noise ignored, the flat classes ground, buildings / vegetation
    structure, every other class object, empty empty."""
    lut = np.full(256, IGNORE_INDEX, dtype=np.uint8)
    for i, name in enumerate(SURROUNDOCC_LABELS.class_names):
        if i == SURROUNDOCC_LABELS.ignore_label:
            continue
        coarse = next((g for g, members in _GROUPS.items() if name in members), "object")
        lut[i] = COARSE_LABELS.empty_label if i == SURROUNDOCC_LABELS.empty_label else COARSE_LABELS.label_of(coarse)
    return lut


#: the lookup table the dataset applies
COARSE_OF = _lut()
