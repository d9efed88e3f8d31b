"""SSCBench-KITTI-360 labels: the label set, the voxel label files, and the sequences they belong to.

Format (docs/dataset-formats.md has the sources). Under the KITTI-360 root::

    data_2d_raw/2013_05_28_drive_%04d_sync/image_00/data_rect/%06d.png   rectified front-left images, 376 x 1408
    data_2d_raw/<seq>/voxels/%06d.label     uint16, one per voxel: SemanticKITTI-style raw ids (10 car, 40 road ...)
    data_2d_raw/<seq>/voxels/%06d.invalid   uint8 0 / 1, one per voxel (a bit-packed file, SemanticKITTI's layout,
                                            is also accepted); every 5th frame has voxels
    data_2d_raw/<seq>/pose.txt, cam0_to_world.txt   (or KITTI-360's data_poses/<seq>/poses.txt, cam0_to_world.txt)
    preprocess/labels/<seq>/%06d_1_1.npy    the same labels already remapped (0..18, 255 = ignore), MonoScene's input
    calibration/perspective.txt, calib_cam_to_velo.txt, calib_cam_to_pose.txt   KITTI-360's calibration

The voxel grid is in the Velodyne frame (x forward, y left, z up), 256 x 256 x 32 voxels of 0.2 m over
``[0, -25.6, -2, 51.2, 25.6, 4.4]`` m, stored C-order ``[x][y][z]`` (z fastest). Raw ids go to the 19 training
labels through SSCBench's ``learning_map`` (0 empty, 1 car ... 18 other-object); ids mapped to 0 other than 0
itself (outlier, bicyclist, motorcyclist, trunk, ...) become 255, and so does every invalid voxel that carries no
label (SSCBench / MonoScene ``preprocess.py``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vg3s.data.labels import LabelSpec
from vg3s.errors import DataError

__all__ = [
    "KITTI360_CLASS_NAMES", "KITTI360_EMPTY_LABEL", "KITTI360_IGNORE_LABEL", "KITTI360_PC_RANGE",
    "KITTI360_VOXEL_SIZE", "KITTI360_SHAPE", "KITTI360_IMAGE_SIZE", "SSCBENCH_SPLITS", "FRAME_STRIDE",
    "LEARNING_MAP", "LEARNING_MAP_INV", "CLASS_FREQUENCIES", "KITTI360_LABELS", "sequence_name", "remap_lut",
    "unpack_bits", "pack_bits", "read_sscbench_voxels", "load_preprocessed_labels", "downsample_labels",
]

#: training labels 0..18 (SSCBench ``kitti_360_class_names``); 255 is ignored
KITTI360_CLASS_NAMES = (
    "empty", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "road", "parking", "sidewalk",
    "other-ground", "building", "fence", "vegetation", "terrain", "pole", "traffic-sign", "other-structure",
    "other-object",
)
KITTI360_EMPTY_LABEL = 0
KITTI360_IGNORE_LABEL = 255
KITTI360_PC_RANGE = (0.0, -25.6, -2.0, 51.2, 25.6, 4.4)
KITTI360_VOXEL_SIZE = 0.2
KITTI360_SHAPE = (256, 256, 32)
#: (H, W) of the rectified images SSCBench uses (MonoScene crops ``img[:376, :1408]``)
KITTI360_IMAGE_SIZE = (376, 1408)
#: SSCBench's sequence split (``dataset/configs/kitti360.yaml``)
SSCBENCH_SPLITS = {"train": (0, 2, 3, 4, 5, 7, 10), "val": (6,), "test": (9,)}
#: raw id -> training label (SSCBench ``kitti360.yaml`` ``learning_map``)
LEARNING_MAP = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 0, 32: 0, 40: 7, 44: 8, 48: 9, 49: 10,
    50: 11, 51: 12, 52: 17, 60: 7, 70: 13, 71: 0, 72: 14, 80: 15, 81: 16, 99: 18, 252: 1, 253: 0, 254: 6, 255: 0,
    256: 5, 257: 5, 258: 4, 259: 5,
}
#: training label -> raw id (``learning_map_inv``)
LEARNING_MAP_INV = {0: 0, 1: 10, 2: 11, 3: 15, 4: 18, 5: 20, 6: 30, 7: 40, 8: 44, 9: 48, 10: 49, 11: 50, 12: 51,
                    13: 70, 14: 72, 15: 80, 16: 81, 17: 52, 18: 99}
#: voxel counts per training label over SSCBench-KITTI-360 (MonoScene ``kitti_360/params.py``); MonoScene's CE
#: weights are ``1 / log(frequency + 0.001)``
CLASS_FREQUENCIES = (2264087502, 20098728, 104972, 96297, 1149426, 4051087, 125103, 105540713, 16292249, 45297267,
                     14454132, 110397082, 6766219, 295883213, 50037503, 1561069, 406330, 30516166, 1950115)
_N_VOXELS = KITTI360_SHAPE[0] * KITTI360_SHAPE[1] * KITTI360_SHAPE[2]
#: SSCBench keeps every 5th frame (``dataset/KITTI-360/README.md:7``)
FRAME_STRIDE = 5
#: display colours of the training labels 0..18 (vg3s's choice, close to SemanticKITTI's palette)
_COLORS = ((255, 255, 255), (100, 150, 245), (100, 230, 245), (30, 60, 150), (80, 30, 180), (100, 80, 250),
           (255, 30, 30), (255, 0, 255), (255, 150, 255), (75, 0, 75), (175, 0, 75), (255, 200, 0), (255, 120, 50),
           (0, 175, 0), (150, 240, 80), (255, 240, 150), (255, 0, 0), (255, 150, 0), (50, 255, 255))
_ORDER = (*range(1, len(KITTI360_CLASS_NAMES)), KITTI360_EMPTY_LABEL)  # vg3s label -> training label

#: the ``kitti360_sscbench`` plugin's labels in vg3s's convention (empty last): vg3s label ``i`` is SSCBench training
#: label ``file_ids[i]`` (car .. other-object, then empty); 255 (invalid) is ignored. CE weights: MonoScene's
#: SSCBench-KITTI-360 weights ``1 / log(frequency + 0.001)`` of :data:`CLASS_FREQUENCIES` (GaussianFormer-2
#: trains KITTI-360 with MonoScene's recipe). A class absent from the ground truth scores 0, as SSCBench's
#: ``SSCMetrics`` (``method/MonoScene/monoscene/loss/sscMetrics.py:102,108``).
KITTI360_LABELS = LabelSpec(
    name="sscbench-kitti360",
    class_names=tuple(KITTI360_CLASS_NAMES[i] for i in _ORDER),
    colors=tuple(_COLORS[i] for i in _ORDER),
    ignore_label=KITTI360_IGNORE_LABEL,
    ce_weights=tuple(float(1.0 / np.log(CLASS_FREQUENCIES[i] + 0.001)) for i in _ORDER),
    camera_names=("image_00",),
    file_ids=_ORDER,
    absent_iou="zero",
)


def sequence_name(number: int) -> str:
    """``2013_05_28_drive_%04d_sync``."""
    return f"2013_05_28_drive_{int(number):04d}_sync"


def remap_lut() -> np.ndarray:
    """Raw id -> training label lookup (SSCBench ``get_remap_lut``: ids mapped to 0, and unknown ids, become 255;
    only 0 stays empty). Length ``max id + 100`` as there."""
    lut = np.zeros(max(LEARNING_MAP) + 100, dtype=np.uint8)
    lut[list(LEARNING_MAP)] = list(LEARNING_MAP.values())
    lut[lut == 0] = KITTI360_IGNORE_LABEL
    lut[0] = KITTI360_EMPTY_LABEL
    return lut


def unpack_bits(packed: np.ndarray) -> np.ndarray:
    """SemanticKITTI's ``unpack``: each byte holds 8 voxels, most significant bit first."""
    return np.unpackbits(np.asarray(packed, dtype=np.uint8), bitorder="big")


def pack_bits(mask: np.ndarray) -> np.ndarray:
    """Inverse of :func:`unpack_bits` (length a multiple of 8)."""
    return np.packbits(np.asarray(mask, dtype=bool).reshape(-1), bitorder="big")


def read_sscbench_voxels(label_path: str | os.PathLike, invalid_path: str | os.PathLike | None,
                         sample: str = "?") -> np.ndarray:
    """Training labels ``[256, 256, 32]`` uint8 (0..18, 255 ignore) from a ``.label`` and its ``.invalid``.

    As SSCBench's preprocessing: voxels with a raw label are never invalid; raw ids go through
    :func:`remap_lut`; invalid voxels become 255. ``invalid_path=None`` reads the labels alone.
    """
    label_path = Path(label_path)
    where = f"sample {sample}: SSCBench voxel labels {label_path}"
    if not label_path.is_file():
        raise DataError(f"{where} do not exist; SSCBench keeps them at data_2d_raw/<sequence>/voxels/<frame>.label")
    if label_path.stat().st_size != 2 * _N_VOXELS:
        raise DataError(f"{where} hold {label_path.stat().st_size} bytes; a 256 x 256 x 32 uint16 grid has "
                        f"{2 * _N_VOXELS}; the file is truncated or not an SSCBench .label")
    raw = np.fromfile(label_path, dtype="<u2")
    lut = remap_lut()
    if int(raw.max()) >= len(lut):
        raise DataError(f"{where} contain raw id {int(raw.max())}, outside SSCBench's learning map (max "
                        f"{max(LEARNING_MAP)})")
    labels = lut[raw]
    if invalid_path is not None:
        invalid_path = Path(invalid_path)
        iw = f"sample {sample}: SSCBench invalid mask {invalid_path}"
        if not invalid_path.is_file():
            raise DataError(f"{iw} does not exist (expected beside the .label)")
        buf = np.fromfile(invalid_path, dtype=np.uint8)
        if len(buf) == _N_VOXELS // 8:  # SemanticKITTI packs 8 voxels per byte
            buf = unpack_bits(buf)
        elif len(buf) != _N_VOXELS:
            raise DataError(f"{iw} holds {len(buf)} bytes; expected {_N_VOXELS} (one per voxel, SSCBench-KITTI-360) "
                            f"or {_N_VOXELS // 8} (bit-packed)")
        if int(buf.max(initial=0)) > 1:
            raise DataError(f"{iw} must hold 0 / 1 values, found {int(buf.max())}")
        labels[(buf == 1) & (raw == 0)] = KITTI360_IGNORE_LABEL
    return labels.reshape(KITTI360_SHAPE)


def load_preprocessed_labels(path: str | os.PathLike, sample: str = "?") -> np.ndarray:
    """Training labels ``[256, 256, 32]`` uint8 from a ``preprocess/labels/<seq>/<frame>_1_1.npy``."""
    path = Path(path)
    where = f"sample {sample}: SSCBench preprocessed labels {path}"
    if not path.is_file():
        raise DataError(f"{where} do not exist; MonoScene's preprocess writes preprocess/labels/<seq>/<frame>_1_1.npy")
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise DataError(f"{where} are corrupt ({type(e).__name__}: {e})") from e
    if a.shape != KITTI360_SHAPE:
        raise DataError(f"{where} have shape {list(a.shape)}, expected {list(KITTI360_SHAPE)}")
    ok = np.isfinite(a) & (a == np.round(a)) & (((a >= 0) & (a < len(KITTI360_CLASS_NAMES))) | (a == 255))
    if not ok.all():
        raise DataError(f"{where} must hold labels 0..18 or 255, found {a[~ok].ravel()[0]!r}")
    return a.astype(np.uint8)


def downsample_labels(labels: np.ndarray, factor: int = 8) -> np.ndarray:
    """``[X / f, Y / f, Z / f]`` uint8 labels of ``labels [X, Y, Z]`` (training ids, 255 ignore), as MonoScene's
    ``_downsample_label`` (``method/MonoScene/monoscene/data/NYU/preprocess.py:102-143``) makes the ``_1_8.npy``
    files: a block with more than 95 % empty or ignored voxels is empty (0) if it has more empty than ignored
    voxels, else 255; any other block takes its most frequent class (the lowest id on a tie)."""
    x, y, z = (n // factor for n in labels.shape)
    blocks = labels.reshape(x, factor, y, factor, z, factor).transpose(0, 2, 4, 1, 3, 5).reshape(x, y, z, -1)
    counts = np.stack([(blocks == c).sum(-1) for c in range(len(KITTI360_CLASS_NAMES))], axis=-1)
    n_ignore = (blocks == KITTI360_IGNORE_LABEL).sum(-1)
    mostly_empty = counts[..., 0] + n_ignore > 0.95 * factor ** 3
    out = np.argmax(counts[..., 1:], axis=-1).astype(np.uint8) + 1
    out[mostly_empty] = np.where(counts[..., 0] > n_ignore, KITTI360_EMPTY_LABEL, KITTI360_IGNORE_LABEL)[mostly_empty]
    return out
