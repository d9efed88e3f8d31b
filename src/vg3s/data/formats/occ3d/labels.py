"""Occ3D-nuScenes labels: the label set, and the ``labels.npz`` files.

Format (docs/dataset-formats.md has the sources): labels live at ``gts/<scene_name>/<sample_token>/labels.npz``
(``np.savez_compressed``) with three ``uint8`` arrays of shape ``[200, 200, 16]`` indexed ``[x, y, z]``:
``semantics`` (0 others, 1 barrier ... 16 vegetation, 17 free: the nuScenes-lidarseg classes) and the 0 / 1
masks ``mask_lidar`` and ``mask_camera``. The grid is in the **ego** frame of the key frame (the ego pose at
the LiDAR timestamp), x forward / y left / z up, over ``[-40, -40, -1, 40, 40, 5.4]`` m with 0.4 m voxels, so
voxel ``[i, j, k]`` has its centre at ``(-40 + 0.4 (i + 0.5), -40 + 0.4 (j + 0.5), -1 + 0.4 (k + 0.5))``.
"""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vg3s.data.files import atomic_path
from vg3s.data.formats.nuscenes.labels import SURROUNDOCC_LABELS
from vg3s.data.geometry import CAMERA_NAMES
from vg3s.data.labels import LabelSpec
from vg3s.errors import DataError

__all__ = [
    "OCC3D_CLASS_NAMES", "OCC3D_FREE_LABEL", "OCC3D_PC_RANGE", "OCC3D_VOXEL_SIZE", "OCC3D_SHAPE", "LABEL_KEYS",
    "LABEL_FILE", "SPARSEOCC_GTS_DIR", "OCC3D_LABELS", "Occ3DLabels", "load_occ3d_labels", "save_occ3d_labels",
]


#: labels 0..17 (SparseOcc / BEVDet ``occ_class_names``)
OCC3D_CLASS_NAMES = (
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
    "vegetation", "free",
)
OCC3D_FREE_LABEL = 17
OCC3D_PC_RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
OCC3D_VOXEL_SIZE = 0.4
OCC3D_SHAPE = (200, 200, 16)
LABEL_KEYS = ("semantics", "mask_lidar", "mask_camera")
LABEL_FILE = "labels.npz"
#: SparseOcc's label directory under the data root: its evaluation picks the class names by this directory's name
#: (``loaders/nuscenes_occ_dataset.py:139-145``)
SPARSEOCC_GTS_DIR = "occ3d"
#: the ``occ3d_nuscenes`` plugin's labels: the 17 non-free classes count for mIoU (inside the camera mask), free is
#: the empty label; no class is ignored. Colours: the nuScenes classes' (the paper's), ``others`` dark grey.
#: Uniform CE weights, as BEVDet-occ / FlashOcc train Occ3D (``class_balance=False``). A class absent from the
#: ground truth is left out of mIoU (NaN), as Occ3D's ``Metric_mIoU`` (SparseOcc ``loaders/old_metrics.py:107,153``).
OCC3D_LABELS = LabelSpec(
    name="occ3d-nuscenes",
    class_names=OCC3D_CLASS_NAMES,
    colors=((64, 64, 64), *SURROUNDOCC_LABELS.colors[1:]),
    short_names=("others", *SURROUNDOCC_LABELS.short_names[1:-1], "free"),
    camera_names=CAMERA_NAMES,
    extra_metrics=("rayiou",),
    absent_iou="nan",
)


@dataclass(frozen=True)
class Occ3DLabels:
    """One sample's labels: ``semantics [X, Y, Z]`` uint8 (0..17) and the ``mask_lidar`` / ``mask_camera``
    bool masks (True = observed)."""

    semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray


def load_occ3d_labels(path: str | os.PathLike, sample: str = "?", shape: tuple[int, int, int] = OCC3D_SHAPE
                      ) -> Occ3DLabels:
    """Read a ``labels.npz``; a missing / corrupt file, a missing key, a wrong shape, dtype or value raises
    :class:`DataError` naming the sample, the file and the field."""
    path = Path(path)
    where = f"sample {sample}: Occ3D labels {path}"
    if not path.is_file():
        raise DataError(f"{where} do not exist; Occ3D keeps them at gts/<scene_name>/<sample_token>/labels.npz "
                        "(check data.root and the info file's occ_path)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in LABEL_KEYS if k not in npz.files]
            if missing:
                raise DataError(f"{where} lack the field(s) {missing}; found {sorted(npz.files)}, expected "
                                f"{list(LABEL_KEYS)}")
            arrays = {k: npz[k] for k in LABEL_KEYS}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise DataError(f"{where} are corrupt or not an .npz archive ({type(e).__name__}: {e}); re-download "
                        "the file") from e
    for key, a in arrays.items():
        if a.shape != tuple(shape):
            raise DataError(f"{where}: field '{key}' has shape {list(a.shape)}, expected {list(shape)}")
        if a.dtype not in (np.uint8, np.bool_):
            raise DataError(f"{where}: field '{key}' has dtype {a.dtype}, expected uint8")
    sem = arrays["semantics"]
    if sem.dtype != np.uint8 or int(sem.max(initial=0)) > OCC3D_FREE_LABEL:
        raise DataError(f"{where}: field 'semantics' must be uint8 labels 0..{OCC3D_FREE_LABEL}, found dtype "
                        f"{sem.dtype} with max {int(sem.max(initial=0))}")
    for key in LABEL_KEYS[1:]:
        if int(arrays[key].max(initial=0)) > 1:
            raise DataError(f"{where}: field '{key}' must be a 0 / 1 mask, found value {int(arrays[key].max())}")
    return Occ3DLabels(sem, arrays["mask_lidar"].astype(bool), arrays["mask_camera"].astype(bool))


def save_occ3d_labels(path: str | os.PathLike, labels: Occ3DLabels) -> None:
    """Atomically write a ``labels.npz`` as Occ3D ships it (compressed, three uint8 arrays)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, semantics=labels.semantics.astype(np.uint8),
                        mask_lidar=labels.mask_lidar.astype(np.uint8), mask_camera=labels.mask_camera.astype(np.uint8))
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())

