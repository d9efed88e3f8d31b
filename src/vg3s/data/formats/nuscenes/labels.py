"""The nuScenes-SurroundOcc label set and the nuScenes image size.

:data:`SURROUNDOCC_LABELS` is the one definition of the nuScenes-SurroundOcc classes in vg3s (the ``nuscenes``
and ``synthetic`` datasets return it from ``label_spec()``): label 0 = noise (predicted, never scored), 1..16 the
classes in the paper's order, 17 = empty; display colours are the paper's ``\\definecolor{n...}`` values (noise
black, empty white); CE weights GaussianFormer-2's ``manual_class_weight`` (``config/prob/nuscenes_gs*.py``).

SurroundOcc label layout (``data.occ_dir``, default ``surroundocc/samples``): download SurroundOcc's
``nuScenes-Occupancy`` release (its ``samples`` folder) and place it so that for every key frame
``<root>/<occ_dir>/<basename of its LIDAR_TOP file>.npy`` exists, e.g.
``n008-2018-08-01-15-16-36-0400__LIDAR_TOP__1533151603547590.pcd.bin.npy``. Each file holds an integer
array ``[n, 4] = ix, iy, iz, label`` of the non-empty voxels of the 200 x 200 x 16 grid over
``[-50, -50, -5, 50, 50, 3]`` m in the LiDAR frame (0.5 m voxels, ``ix = floor((x + 50) / 0.5)``), labels
0 (noise) and 1..16 (the paper's class order); every voxel not listed is empty (17).
"""

from __future__ import annotations

from vg3s.data.geometry import CAMERA_NAMES
from vg3s.data.labels import LabelSpec

__all__ = ["SURROUNDOCC_LABELS", "NUSCENES_NATIVE_SIZE"]

#: (H, W) of the nuScenes camera images
NUSCENES_NATIVE_SIZE = (900, 1600)

#: (name, table header, colour) of labels 1..16, the paper's order
_CLASSES = (
    ("barrier", "barrier", (255, 120, 50)),
    ("bicycle", "bicycle", (255, 192, 203)),
    ("bus", "bus", (255, 255, 0)),
    ("car", "car", (0, 150, 245)),
    ("construction_vehicle", "const. veh.", (0, 255, 255)),
    ("motorcycle", "motorcycle", (200, 180, 0)),
    ("pedestrian", "pedestrian", (255, 0, 0)),
    ("traffic_cone", "traffic cone", (255, 240, 150)),
    ("trailer", "trailer", (135, 60, 0)),
    ("truck", "truck", (160, 32, 240)),
    ("driveable_surface", "drive. suf.", (255, 0, 255)),
    ("other_flat", "other flat", (139, 137, 137)),
    ("sidewalk", "sidewalk", (75, 0, 75)),
    ("terrain", "terrain", (150, 240, 80)),
    ("manmade", "manmade", (213, 213, 213)),
    ("vegetation", "vegetation", (0, 175, 0)),
)

#: GaussianFormer-2's ``manual_class_weight`` for labels 0..17 as written in its configs (they sum to
#: 18.00000001; the loss L1-normalises them, as the reference)
_MANUAL_CLASS_WEIGHTS = (
    1.01552756, 1.06897009, 1.30013094, 1.07253735, 0.94637502, 1.10087012,
    1.26960524, 1.06258364, 1.189019, 1.06217292, 1.00595144, 0.85706115,
    1.03923299, 0.90867526, 0.8936431, 0.85486129, 0.8527829, 0.5,
)

SURROUNDOCC_LABELS = LabelSpec(
    name="nuscenes-surroundocc",
    class_names=("noise", *(c[0] for c in _CLASSES), "empty"),
    short_names=("noise", *(c[1] for c in _CLASSES), "empty"),
    colors=((0, 0, 0), *(c[2] for c in _CLASSES), (255, 255, 255)),
    ignore_label=0,
    ce_weights=_MANUAL_CLASS_WEIGHTS,
    camera_names=CAMERA_NAMES,
)
