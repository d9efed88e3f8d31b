"""Re-exports of the nuScenes format (:mod:`vg3s.data.formats.nuscenes`): its label set and the info-file builder,
for older imports."""

from .formats.nuscenes.devkit import INFO_FORMATS, bevdet_record, build_nuscenes_infos
from .formats.nuscenes.labels import NUSCENES_NATIVE_SIZE, SURROUNDOCC_LABELS
from .formats.occ3d.infos import BEVDET_INFO_NAMES

__all__ = ["SURROUNDOCC_LABELS", "NUSCENES_NATIVE_SIZE", "BEVDET_INFO_NAMES", "INFO_FORMATS", "build_nuscenes_infos",
           "bevdet_record"]
