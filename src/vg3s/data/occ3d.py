"""Re-exports of the Occ3D-nuScenes format (:mod:`vg3s.data.formats.occ3d`: labels, info files, dataset, writer),
for older imports."""

from .formats.occ3d.infos import (
    BEVDET_INFO_NAMES,
    SPARSEOCC_INFO_NAMES,
    Occ3DFrame,
    load_bevdet_infos,
    occ3d_frames,
)
from .formats.occ3d.labels import (
    LABEL_KEYS,
    OCC3D_CLASS_NAMES,
    OCC3D_FREE_LABEL,
    OCC3D_LABELS,
    OCC3D_PC_RANGE,
    OCC3D_SHAPE,
    OCC3D_VOXEL_SIZE,
    SPARSEOCC_GTS_DIR,
    Occ3DLabels,
    load_occ3d_labels,
    save_occ3d_labels,
)
from .formats.occ3d.reader import Occ3DDataset, occ3d_ray_origins
from .formats.occ3d.writer import write_occ3d_synthetic

__all__ = [
    "OCC3D_CLASS_NAMES", "OCC3D_FREE_LABEL", "OCC3D_PC_RANGE", "OCC3D_VOXEL_SIZE", "OCC3D_SHAPE", "LABEL_KEYS",
    "BEVDET_INFO_NAMES", "SPARSEOCC_INFO_NAMES", "SPARSEOCC_GTS_DIR", "OCC3D_LABELS", "Occ3DLabels", "Occ3DDataset",
    "Occ3DFrame", "load_occ3d_labels", "save_occ3d_labels", "load_bevdet_infos", "occ3d_frames", "occ3d_ray_origins",
    "write_occ3d_synthetic",
]
