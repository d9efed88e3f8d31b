"""Re-exports of the SSCBench-KITTI-360 format (:mod:`vg3s.data.formats.kitti360`: labels, calibration, dataset,
writer), for older imports."""

from .formats.kitti360.calib import (
    SSCBENCH_CAM_TO_VELO,
    SSCBENCH_P,
    Kitti360Calib,
    load_kitti360_calib,
    read_cam_to_pose,
    read_cam_to_velo,
    read_perspective,
    read_poses,
)
from .formats.kitti360.labels import (
    CLASS_FREQUENCIES,
    KITTI360_CLASS_NAMES,
    KITTI360_EMPTY_LABEL,
    KITTI360_IGNORE_LABEL,
    KITTI360_IMAGE_SIZE,
    KITTI360_LABELS,
    KITTI360_PC_RANGE,
    KITTI360_SHAPE,
    KITTI360_VOXEL_SIZE,
    LEARNING_MAP,
    LEARNING_MAP_INV,
    SSCBENCH_SPLITS,
    downsample_labels,
    load_preprocessed_labels,
    pack_bits,
    read_sscbench_voxels,
    remap_lut,
    sequence_name,
    unpack_bits,
)
from .formats.kitti360.reader import Kitti360Dataset, Kitti360Frame, split_sequences, sscbench_frames
from .formats.kitti360.writer import write_kitti360_synthetic

__all__ = [
    "KITTI360_CLASS_NAMES", "KITTI360_EMPTY_LABEL", "KITTI360_IGNORE_LABEL", "KITTI360_PC_RANGE",
    "KITTI360_VOXEL_SIZE", "KITTI360_SHAPE", "KITTI360_IMAGE_SIZE", "SSCBENCH_SPLITS", "LEARNING_MAP",
    "LEARNING_MAP_INV", "CLASS_FREQUENCIES", "sequence_name", "remap_lut", "unpack_bits", "pack_bits",
    "read_sscbench_voxels", "load_preprocessed_labels", "downsample_labels", "SSCBENCH_P", "SSCBENCH_CAM_TO_VELO",
    "read_perspective", "read_cam_to_velo", "read_cam_to_pose", "read_poses", "KITTI360_LABELS", "Kitti360Dataset",
    "Kitti360Calib", "load_kitti360_calib", "Kitti360Frame", "split_sequences", "sscbench_frames",
    "write_kitti360_synthetic",
]
