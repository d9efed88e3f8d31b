"""Re-exports of the GaussianFormer info-file format (:mod:`vg3s.data.formats.nuscenes.infos`), for older
imports."""

from .formats.nuscenes.infos import (
    INFO_NAMES,
    OCC_DIR,
    convert_infos_file,
    convert_mmdet3d_infos,
    frame_record,
    info_file,
    is_mmdet3d_layout,
    occ_path_of,
    validate_infos,
)

__all__ = ["INFO_NAMES", "OCC_DIR", "frame_record", "info_file", "validate_infos", "occ_path_of",
           "is_mmdet3d_layout", "convert_mmdet3d_infos", "convert_infos_file"]
