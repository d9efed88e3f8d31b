"""SSCBench-KITTI-360: voxel labels, calibration and poses, the front-left camera model, and the synthetic world.

Format (docs/dataset-formats.md has the sources). Under the KITTI-360 root::

    data_2d_raw/2013_05_28_drive_%04d_sync/image_00/data_rect/%06d.png   rectified front-left images, 376 x 1408
    data_2d_raw/<seq>/voxels/%06d.label     uint16, one per voxel: SemanticKITTI-style raw ids (10 car, 40 road ...)
    data_2d_raw/<seq>/voxels/%06d.invalid   uint8 0 / 1, one per voxel (a bit-packed file, SemanticKITTI's layout,
                                            is also accepted); every 5th frame has voxels
    data_2d_raw/<seq>/pose.txt, cam0_to_world.txt   (or KITTI-360's data_poses/<seq>/poses.txt, cam0_to_world.txt)
    preprocess/labels/<seq>/%06d_1_1.npy    the same labels already remapped (0..18, 255 = ignore), MonoScene's input
    calibration/perspective.txt, calib_cam_to_velo.txt, calib_cam_to_pose.txt   KITTI-360's calibration

A root laid out as SSCBench's README shows it (``dataset/KITTI-360/README.md:14-74``) has no ``calibration/``:
the benchmark's baseline carries its own (MonoScene ``kitti_360_dataset.py:247-301``: :data:`SSCBENCH_P`,
:data:`SSCBENCH_CAM_TO_VELO`), which vg3s then uses; a root with KITTI-360's ``calibration/`` uses those files.
Calibration text lines that are not numbers (``calib_time: 09-Jan-2012 ...``) are skipped, as the devkit's
``readVariable`` reads only the keys it asks for.

The voxel grid is in the Velodyne frame (x forward, y left, z up), 256 x 256 x 32 voxels of 0.2 m over
``[0, -25.6, -2, 51.2, 25.6, 4.4]`` m, stored C-order ``[x][y][z]`` (z fastest). Raw ids go to the 19 training
labels through SSCBench's ``learning_map`` (0 empty, 1 car ... 18 other-object); ids mapped to 0 other than 0
itself (outlier, bicyclist, motorcyclist, trunk, ...) become 255, and so does every invalid voxel that carries no
label (SSCBench / MonoScene ``preprocess.py``). The camera model is the benchmark's by default: a Velodyne point
``p`` goes to pixels as ``K @ inv(T_cam0_to_velo) @ p`` with ``K = P_rect_00[:, :3]`` (MonoScene
``kitti_360_dataset.py:70-73,286-300``, no ``R_rect_00``). ``apply_r_rect=True`` gives KITTI-360's devkit's
``K @ R_rect_00 @ inv(T_cam0_to_velo) @ p`` (``TrVeloToRect``) instead; with KITTI-360's 0.4 degree ``R_rect_00`` the
two differ by up to about 7 px.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vg3s.errors import DataError
from vg3s.occupancy.rayiou import lidar_ray_directions

from .configs import SyntheticConfig
from .dataset import MultiViewDataset
from .export import (
    generation_range,
    scene_labels_and_lidar_visibility,
    split_scenes,
    synthetic_lidar2ego,
    write_manifest,
)
from .files import atomic_path, save_image
from .geometry import yaw_matrix
from .labels import LabelSpec
from .render import render_view
from .world import EMPTY, CameraCalib

log = logging.getLogger(__name__)

__all__ = [
    "KITTI360_CLASS_NAMES", "KITTI360_EMPTY_LABEL", "KITTI360_IGNORE_LABEL", "KITTI360_PC_RANGE",
    "KITTI360_VOXEL_SIZE", "KITTI360_SHAPE", "KITTI360_IMAGE_SIZE", "SSCBENCH_SPLITS", "LEARNING_MAP",
    "LEARNING_MAP_INV", "CLASS_FREQUENCIES", "sequence_name", "remap_lut", "unpack_bits", "pack_bits",
    "read_sscbench_voxels", "load_preprocessed_labels", "downsample_labels", "SSCBENCH_P", "SSCBENCH_CAM_TO_VELO",
    "read_perspective", "read_cam_to_velo", "read_cam_to_pose",
    "read_poses", "KITTI360_LABELS", "Kitti360Dataset", "Kitti360Calib", "load_kitti360_calib", "Kitti360Frame",
    "split_sequences", "sscbench_frames",
    "write_kitti360_synthetic",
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
#: the calibration SSCBench's baseline projects with (MonoScene ``kitti_360_dataset.py:253-285``, KITTI-360's
#: ``P_rect_00`` and ``calib_cam_to_velo.txt``): ``[3, 4]`` rectified projection and unrectified camera 0 -> Velodyne
SSCBENCH_P = ((552.554261, 0.0, 682.049453, 0.0), (0.0, 552.554261, 238.769549, 0.0), (0.0, 0.0, 1.0, 0.0))
SSCBENCH_CAM_TO_VELO = ((0.04307104361, -0.08829286498, 0.995162929, 0.8043914418),
                        (-0.999004371, 0.007784614041, 0.04392796942, 0.2993489574),
                        (-0.01162548558, -0.9960641394, -0.08786966659, -0.1770225824))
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


# --------------------------------------------------------------------------- calibration and poses
def _read_keyed(path: Path, what: str) -> dict[str, str]:
    """``key: values`` lines of a devkit calibration file, values unparsed: like the devkit's ``readVariable``
    (``kitti360scripts/devkits/commons/loadCalibration.py:9-33``), only the keys asked for are parsed
    (:func:`_matrix`), so text lines (``calib_time: 09-Jan-2012 13:57:47``) do no harm."""
    if not path.is_file():
        raise DataError(f"KITTI-360 calibration {path} does not exist; download KITTI-360's calibration and put "
                        f"calibration/ under the dataset root ({what}), or remove calibration/ to use SSCBench's "
                        "built-in calibration")
    out = {}
    for line in path.read_text().splitlines():
        key, sep, rest = line.partition(":")
        if sep:
            out[key.strip()] = rest
    return out


def _matrix(values: dict[str, str], key: str, rows: int, cols: int, path: Path) -> np.ndarray:
    if key not in values:
        raise DataError(f"KITTI-360 calibration {path} has no '{key}'; found {sorted(values)}")
    try:
        v = [float(x) for x in values[key].split()]
    except ValueError as e:
        raise DataError(f"KITTI-360 calibration {path}: '{key}' is not numeric: {e}") from e
    if len(v) != rows * cols:
        raise DataError(f"KITTI-360 calibration {path}: '{key}' has {len(v)} values, expected "
                        f"{rows * cols} ({rows} x {cols})")
    return np.asarray(v, dtype=np.float64).reshape(rows, cols)


def _rigid4(m34: np.ndarray) -> np.ndarray:
    return np.concatenate([m34, [[0.0, 0.0, 0.0, 1.0]]])


def read_perspective(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``perspective.txt``: ``{'P_rect_00': [3, 4], 'R_rect_00': [3, 3], 'S_rect_00': [2] (W, H) if present}``."""
    path = Path(path)
    values = _read_keyed(path, "perspective.txt")
    out = {"P_rect_00": _matrix(values, "P_rect_00", 3, 4, path), "R_rect_00": _matrix(values, "R_rect_00", 3, 3, path)}
    if "S_rect_00" in values:
        out["S_rect_00"] = _matrix(values, "S_rect_00", 1, 2, path)[0]
    return out


def read_cam_to_velo(path: str | os.PathLike) -> np.ndarray:
    """``calib_cam_to_velo.txt``: ``[4, 4]`` from the (unrectified) camera 0 to the Velodyne (12 numbers)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"KITTI-360 calibration {path} does not exist; download KITTI-360's calibration and put "
                        "calibration/ under the dataset root")
    try:
        v = np.asarray(path.read_text().split(), dtype=np.float64)
    except ValueError as e:
        raise DataError(f"KITTI-360 calibration {path} is not numeric: {e}") from e
    if v.size != 12:
        raise DataError(f"KITTI-360 calibration {path} holds {v.size} numbers, expected 12 (a 3 x 4 matrix)")
    return _rigid4(v.reshape(3, 4))


def read_cam_to_pose(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``calib_cam_to_pose.txt``: ``{'image_00' .. : [4, 4]}`` camera to the GPS / IMU (pose) frame."""
    path = Path(path)
    values = _read_keyed(path, "calib_cam_to_pose.txt")
    return {k: _rigid4(_matrix(values, k, 3, 4, path)) for k in sorted(values) if k.startswith("image_")}


def read_poses(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """A pose file ``{frame: [4, 4]}``: rows ``frame`` + 12 (``poses.txt``, IMU to world) or 16 numbers
    (``cam0_to_world.txt``, rectified camera 0 to world)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"KITTI-360 pose file {path} does not exist")
    poses = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            v = np.asarray(line.split(), dtype=np.float64)
        except ValueError as e:
            raise DataError(f"KITTI-360 pose file {path} line {n} is not numeric: {e}") from e
        if v.size not in (13, 17) or v[0] != int(v[0]):
            raise DataError(f"KITTI-360 pose file {path} line {n} has {v.size} numbers; expected a frame index and "
                            "12 (3 x 4) or 16 (4 x 4) matrix entries")
        poses[int(v[0])] = _rigid4(v[1:13].reshape(3, 4)) if v.size == 13 else v[1:].reshape(4, 4)
    return poses


@dataclass(frozen=True)
class Kitti360Calib:
    """Front-left camera (``image_00``) calibration.

    Attributes:
        K: ``[3, 3]`` rectified intrinsics (``P_rect_00[:, :3]``).
        R_rect: ``[3, 3]`` rectifying rotation (unrectified -> rectified camera 0); ``None`` with SSCBench's built-in
            calibration, which has none.
        cam_to_velo: ``[4, 4]`` unrectified camera 0 -> Velodyne.
        image_size: ``(H, W)`` of the rectified images (``S_rect_00``, else :data:`KITTI360_IMAGE_SIZE`).
        cam_to_pose: ``[4, 4]`` unrectified camera 0 -> GPS / IMU frame, if ``calib_cam_to_pose.txt`` exists.
        apply_r_rect: project through ``R_rect`` (KITTI-360's devkit) or not (SSCBench's baseline).
        source: where the calibration came from and which convention it projects with (logged by the dataset).
    """

    K: np.ndarray
    R_rect: np.ndarray | None
    cam_to_velo: np.ndarray
    image_size: tuple[int, int]
    cam_to_pose: np.ndarray | None = None
    apply_r_rect: bool = False
    source: str = ""

    @property
    def velo2cam(self) -> np.ndarray:
        """``[4, 4]`` Velodyne -> camera 0: the devkit's ``TrVeloToRect = R_rect_00 @ inv(cam_to_velo)`` with
        :attr:`apply_r_rect`, else SSCBench's ``inv(cam_to_velo)`` (MonoScene ``kitti_360_dataset.py:290``)."""
        r = np.eye(4)
        if self.apply_r_rect:
            r[:3, :3] = self.R_rect
        return r @ np.linalg.inv(self.cam_to_velo)

    @property
    def lidar2img(self) -> np.ndarray:
        """``[4, 4]`` Velodyne (label) frame -> pixels: ``lidar2img @ [x, y, z, 1] = [u d, v d, d, 1]``."""
        k4 = np.eye(4)
        k4[:3, :3] = self.K
        return k4 @ self.velo2cam


def _convention(apply_r_rect: bool) -> str:
    return ("R_rect_00 applied (KITTI-360 devkit, data.apply_r_rect=true)" if apply_r_rect else
            "without R_rect_00 (SSCBench's baseline MonoScene; data.apply_r_rect=true applies it)")


def load_kitti360_calib(root: str | os.PathLike, apply_r_rect: bool = False) -> Kitti360Calib:
    """The front-left camera's calibration: from ``<root>/calibration`` (KITTI-360's files) if the root has one,
    else SSCBench's built-in :data:`SSCBENCH_P` / :data:`SSCBENCH_CAM_TO_VELO` (the README's layout has no
    ``calibration/``), which has no ``R_rect_00``, so ``apply_r_rect`` needs the files."""
    cal = Path(root) / "calibration"
    if not cal.is_dir():
        if apply_r_rect:
            raise DataError(f"data.apply_r_rect=true needs R_rect_00 from {cal / 'perspective.txt'}, and {root} has no "
                            "calibration/ (SSCBench's layout); put KITTI-360's calibration/ there or set "
                            "data.apply_r_rect=false (the benchmark's convention)")
        p = np.asarray(SSCBENCH_P)
        return Kitti360Calib(p[:, :3], None, _rigid4(np.asarray(SSCBENCH_CAM_TO_VELO)), KITTI360_IMAGE_SIZE, None,
                             False, f"SSCBench's built-in calibration (no {cal}), {_convention(False)}")
    persp = read_perspective(cal / "perspective.txt")
    k = persp["P_rect_00"][:, :3]
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise DataError(f"KITTI-360 calibration {cal / 'perspective.txt'}: P_rect_00 has non-positive focal lengths")
    size = KITTI360_IMAGE_SIZE
    if "S_rect_00" in persp:
        size = (int(persp["S_rect_00"][1]), int(persp["S_rect_00"][0]))
    pose_file = cal / "calib_cam_to_pose.txt"
    cam_to_pose = read_cam_to_pose(pose_file).get("image_00") if pose_file.is_file() else None
    return Kitti360Calib(k, persp["R_rect_00"], read_cam_to_velo(cal / "calib_cam_to_velo.txt"), size, cam_to_pose,
                         bool(apply_r_rect), f"{cal} (KITTI-360's files), {_convention(bool(apply_r_rect))}")


# --------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class Kitti360Frame:
    """One SSCBench sample (one camera, ``S = 1``).

    Attributes:
        lidar2img: ``[1, 4, 4]`` label (Velodyne) frame -> pixels of the front-left image.
        pose: ``[4, 4]`` IMU -> world of the frame, if a pose file lists it.
        velo2world: ``[4, 4]`` Velodyne -> world (``pose @ cam_to_pose @ inv(cam_to_velo)``, the devkit's chain),
            if the pose and ``calib_cam_to_pose.txt`` are there; relates the frames of a sequence (temporal input:
            ``lidar2img_prev = lidar2img @ inv(velo2world_prev) @ velo2world``).
        segment: the run of the sequence the frame is in: a new run starts after a gap in SSCBench's 5-frame
            sampling (frames missing, as between the synthetic writer's scenes); temporal windows stay in a run.
    """

    sequence: str
    frame: int
    image_file: Path
    label_file: Path
    invalid_file: Path
    preprocessed_file: Path
    lidar2img: np.ndarray
    pose: np.ndarray | None
    velo2world: np.ndarray | None
    segment: int = 0

    @property
    def token(self) -> str:
        return f"{self.sequence}/{self.frame:06d}"

    def load_labels(self) -> np.ndarray:
        """``[256, 256, 32]`` uint8 training labels: from ``voxels/`` if present, else the preprocessed ``.npy``."""
        if self.label_file.is_file() or not self.preprocessed_file.is_file():
            return read_sscbench_voxels(self.label_file, self.invalid_file, self.token)
        return load_preprocessed_labels(self.preprocessed_file, self.token)


def split_sequences(root: str | os.PathLike, split: str) -> list[str]:
    """The sequences of ``split``: from ``manifest.json`` (written by :func:`write_kitti360_synthetic`) if the
    root has one, else SSCBench's :data:`SSCBENCH_SPLITS`."""
    man = Path(root) / "manifest.json"
    if man.is_file():
        splits = json.loads(man.read_text()).get("splits", {})
        if split in splits:
            return list(splits[split])
    if split not in SSCBENCH_SPLITS:
        raise DataError(f"unknown SSCBench split {split!r}; use one of {sorted(SSCBENCH_SPLITS)}")
    return [sequence_name(n) for n in SSCBENCH_SPLITS[split]]


def _pose_file(seq_dir: Path, root: Path, seq: str) -> Path | None:
    for p in (seq_dir / "pose.txt", seq_dir / "poses.txt", root / "data_poses" / seq / "poses.txt"):
        if p.is_file():
            return p
    return None


#: SSCBench keeps every 5th frame (``dataset/KITTI-360/README.md:7``)
_FRAME_STRIDE = 5


def sscbench_frames(root: str | os.PathLike, sequences: Sequence[str], calib: Kitti360Calib | None = None,
                    preprocess_dir: str = "preprocess") -> list[Kitti360Frame]:
    """The samples of ``sequences``, sorted by sequence and frame: every frame with a ``voxels/*.label`` (or, for
    a root with only the preprocessed labels, a ``<preprocess_dir>/labels/<seq>/*_1_1.npy``). ``calib``: default
    :func:`load_kitti360_calib` of ``root`` (the benchmark's convention)."""
    root = Path(root)
    calib = load_kitti360_calib(root) if calib is None else calib
    frames = []
    for seq in sequences:
        seq_dir = root / "data_2d_raw" / seq
        pre_dir = root / preprocess_dir / "labels" / seq
        ids = {int(p.stem) for p in (seq_dir / "voxels").glob("*.label") if p.stem.isdigit()}
        ids |= {int(p.name[:-len("_1_1.npy")]) for p in pre_dir.glob("*_1_1.npy") if p.name[:-8].isdigit()}
        if not ids:
            raise DataError(f"SSCBench sequence {seq} has no samples: no {seq_dir / 'voxels'}/*.label and no "
                            f"{pre_dir}/*_1_1.npy under the root {root}")
        pf = _pose_file(seq_dir, root, seq)
        poses = read_poses(pf) if pf is not None else {}
        img_dir = seq_dir / "image_00" / "data_rect"
        segment, prev = 0, None
        for i in sorted(ids):
            if prev is not None and i - prev > _FRAME_STRIDE:
                segment += 1
            prev = i
            image = img_dir / f"{i:06d}.png"  # SSCBench's names; raw KITTI-360 uses 10 digits
            if not image.is_file() and (img_dir / f"{i:010d}.png").is_file():
                image = img_dir / f"{i:010d}.png"
            pose = poses.get(i)
            velo2world = None
            if pose is not None and calib.cam_to_pose is not None:
                velo2world = pose @ calib.cam_to_pose @ np.linalg.inv(calib.cam_to_velo)
            frames.append(Kitti360Frame(seq, i, image, seq_dir / "voxels" / f"{i:06d}.label",
                                        seq_dir / "voxels" / f"{i:06d}.invalid", pre_dir / f"{i:06d}_1_1.npy",
                                        calib.lidar2img[None].copy(), pose, velo2world, segment))
    return frames


class Kitti360Dataset(MultiViewDataset):
    """SSCBench-KITTI-360 samples: the front-left image (``S = 1``) and the voxel labels, in vg3s's label ids
    (:data:`KITTI360_LABELS`: SSCBench's training labels remapped so empty is last; 255 stays ignored).

    ``lidar2img`` maps the Velodyne (label) frame to pixels (:attr:`Kitti360Calib.lidar2img`); with
    ``num_frames > 1`` the earlier samples of the sequence are projected through the poses
    (``lidar2img @ inv(velo2world_prev) @ velo2world``), which needs the pose files and ``calib_cam_to_pose.txt``.

    Args:
        root: the KITTI-360 root; sequences: the sequences of the split (:func:`split_sequences`).
        preprocess_dir, apply_r_rect: see :class:`~vg3s.data.datasets.Kitti360DataConfig`.
        grid, image_size, num_frames, photometric, flip, seed: see :class:`~vg3s.data.dataset.MultiViewDataset`.
    """

    def __init__(self, root: str | os.PathLike, sequences: Sequence[str], grid, image_size=None, num_frames: int = 1,
                 photometric: bool = False, flip: bool = False, seed: int = 0, preprocess_dir: str = "preprocess",
                 apply_r_rect: bool = False) -> None:
        super().__init__(root, grid, KITTI360_LABELS, image_size, num_frames, photometric, flip, seed)
        if tuple(grid.shape) != KITTI360_SHAPE:
            raise DataError(f"data.grid gives {list(grid.shape)} voxels, but SSCBench-KITTI-360 labels are "
                            f"{list(KITTI360_SHAPE)} over {list(KITTI360_PC_RANGE)} m; keep data.grid's default")
        self.calib = load_kitti360_calib(self.root, apply_r_rect)
        log.info("KITTI-360 calibration: %s", self.calib.source)
        self.frames = sscbench_frames(self.root, sequences, self.calib, preprocess_dir=preprocess_dir)
        if self.num_frames > 1 and any(f.velo2world is None for f in self.frames):
            raise DataError(f"data.num_frames={self.num_frames} needs every sample's pose (pose.txt / poses.txt) and "
                            f"{self.root / 'calibration' / 'calib_cam_to_pose.txt'}; use num_frames=1 without them")
        self._lut = KITTI360_LABELS.file_lut()
        self._set_native_size(self.frames[0].image_file, self.frames[0].token)

    def __len__(self) -> int:
        return len(self.frames)

    def label_grid(self, index: int) -> torch.Tensor:
        return torch.from_numpy(self._lut[self.frames[index].load_labels()])

    def __getitem__(self, index: int) -> dict[str, Any]:
        cur = self.frames[index]
        window = self._window(self.frames, index, lambda f: (f.sequence, f.segment))
        native = np.stack([f.lidar2img if f is cur else f.lidar2img @ np.linalg.inv(f.velo2world) @ cur.velo2world
                           for f in window])
        images, l2i, flip = self._views([[f.image_file] for f in window], native, self._rng(index), cur.token)
        labels = self.label_grid(index)
        meta = {"token": cur.token, "scene": cur.sequence, "index": index, "frame": cur.frame,
                "image_files": [str(f.image_file) for f in window], "occ_file": str(cur.label_file),
                "native_size": self.native_size, "image_size": self.image_size, "flipped": flip}
        return {"images": torch.from_numpy(images), "lidar2img": torch.from_numpy(l2i),
                "occupancy": labels, "meta": meta}


# --------------------------------------------------------------------------- the synthetic world
#: synthetic (nuScenes) label -> SSCBench training label: noise -> ignore, the 16 classes to their nearest kin
_FROM_SYNTHETIC = np.array([255, 12, 2, 5, 1, 5, 3, 6, 18, 5, 4, 7, 10, 9, 14, 11, 13, 0], dtype=np.uint8)
_RECT = (0.004, -0.002, 0.003)  # yaw, pitch, roll of the synthetic rectification (radians; KITTI-360's: ~0.4 deg)
_BASELINE = 0.6  # m: the synthetic image_01 to the right of image_00 (KITTI-360's stereo baseline is about 0.6 m)
_SIDE_Y = 0.75  # m: the synthetic side cameras image_02 / image_03, left / right of image_00
#: camera (x right, y down, z ahead) -> ego axes of cameras looking left (image_02) and right (image_03)
_SIDE_AXES = {"image_02": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)),
              "image_03": ((-1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, -1.0, 0.0))}


def _synthetic_camera(native: tuple[int, int], velo2ego: np.ndarray) -> tuple[CameraCalib, np.ndarray]:
    """``(CameraCalib of the rectified camera 0 in the ego frame, R_rect [3, 3])``: SSCBench's own camera
    (:data:`SSCBENCH_P` scaled to ``native``, :data:`SSCBENCH_CAM_TO_VELO`) behind a small rectifying rotation, so
    the benchmark's projection (no ``R_rect_00``) is as far from the rendered images as on KITTI-360."""
    h, w = native
    k = np.diag([w / KITTI360_IMAGE_SIZE[1], h / KITTI360_IMAGE_SIZE[0], 1.0]) @ np.asarray(SSCBENCH_P)[:, :3]
    r4 = np.eye(4)
    r4[:3, :3] = yaw_matrix(*_RECT)
    rect2ego = velo2ego @ _rigid4(np.asarray(SSCBENCH_CAM_TO_VELO)) @ r4.T  # p_rect = R_rect p_unrect
    return CameraCalib("image_00", k, rect2ego), r4[:3, :3]


def _rows(m: np.ndarray) -> str:
    return " ".join(f"{x:.12e}" for x in np.asarray(m).ravel())


def _write_calibration(cal: Path, cam: CameraCalib, r_rect: np.ndarray, velo2ego: np.ndarray,
                       native: tuple[int, int]) -> None:
    """KITTI-360's three calibration files, complete for the devkit's readers (``loadCalibration.py``:
    ``P_rect_00/01``, ``R_rect_00/01``; ``image_00 .. image_03``); only image_00 has images. The pose (GPS / IMU)
    frame is the ego frame; image_01 is image_00's rectified stereo partner (``R_rect_01 = I``)."""
    r4 = np.eye(4)
    r4[:3, :3] = r_rect
    cam0 = cam.cam2ego @ r4  # unrectified camera 0 -> ego
    right = np.eye(4)
    right[0, 3] = _BASELINE
    cams = {"image_00": cam0, "image_01": cam.cam2ego @ right}
    for c, (name, axes) in enumerate(_SIDE_AXES.items()):
        side = np.eye(4)
        side[:3, :3] = np.asarray(axes).T
        side[:3, 3] = cam.cam2ego[:3, 3] + [0.0, _SIDE_Y * (1 - 2 * c), 0.0]
        cams[name] = side
    p0 = np.concatenate([cam.intrinsic, np.zeros((3, 1))], axis=1)
    p1 = p0.copy()
    p1[0, 3] = -cam.intrinsic[0, 0] * _BASELINE  # KITTI's P_rect_01: rectified camera 0 coordinates -> image_01
    size = f"{native[1]:.6e} {native[0]:.6e}"
    files = {
        # a text line as KITTI-360's own files have one; the devkit's readVariable skips it
        "perspective.txt": (f"calib_time: vg3s synthetic world\nP_rect_00: {_rows(p0)}\nR_rect_00: {_rows(r_rect)}\n"
                            f"S_rect_00: {size}\nP_rect_01: {_rows(p1)}\nR_rect_01: {_rows(np.eye(3))}\n"
                            f"S_rect_01: {size}\n"),
        "calib_cam_to_velo.txt": _rows((np.linalg.inv(velo2ego) @ cam0)[:3]) + "\n",
        "calib_cam_to_pose.txt": "".join(f"{name}: {_rows(m[:3])}\n" for name, m in cams.items()),
    }
    for name, text in files.items():
        with atomic_path(cal / name) as tmp:
            tmp.write_text(text)


def _save_npy(path: Path, a: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, a)


def write_kitti360_synthetic(root: str | os.PathLike, synth: SyntheticConfig, show_progress: bool = True) -> Path:
    """Write the synthetic world in SSCBench-KITTI-360 layout under ``root`` (one camera); returns ``root``.

    What SSCBench's README shows (``dataset/KITTI-360/README.md:14-74``) and its baseline reads (MonoScene
    ``kitti_360_dataset.py:34-89,150-192``), plus KITTI-360's ``calibration/`` (:func:`_write_calibration`):

    * sequences are the benchmark's (``SSCBENCH_SPLITS``: train scenes go to 0000, 0002, ... in turn, val scenes
      to 0006; the split is also in ``manifest.json``, written last); the scenes of one sequence follow each other
      with one 5-frame sample left out between them, so their frames form separate runs
      (:attr:`Kitti360Frame.segment`); key frame ``f`` of a scene is frame ``5 f`` after its start;
    * ``image_00/data_rect/%06d.png`` at ``synth.native_size`` (the benchmark's 376 x 1408 by default in
      ``data generate``; MonoScene assumes that size), rendered through SSCBench's own camera
      (:func:`_synthetic_camera`);
    * ``voxels/%06d.label`` (raw ids: the synthetic classes' nearest SSCBench class, noise -> ignore),
      ``.invalid`` (one byte per voxel: voxels no SparseOcc LiDAR ray from the scene's key frames crosses) and
      ``.bin`` (the voxelised scan: the voxels the rays end in, bit-packed as SemanticKITTI's ``.bin``, which
      SSCBench's ``io_data.py:148`` unpacks; SSCBench's KITTI-360 code only globs them, so the packing is
      inferred);
    * ``preprocess/labels/<seq>/%06d_1_1.npy`` (float32 training labels, 255 invalid: ``preprocess.py:77-89``) and
      ``_1_8.npy`` (:func:`downsample_labels`);
    * ``pose.txt`` (GPS / IMU = ego -> world) and ``cam0_to_world.txt`` (rectified camera 0 -> world).

    The Velodyne frame is the synthetic LiDAR's position with KITTI's axes (x forward, y left, z up).
    """
    root = Path(root)
    native = (int(synth.native_size[0]), int(synth.native_size[1]))
    velo2ego = np.eye(4)
    velo2ego[:3, 3] = synthetic_lidar2ego()[:3, 3]
    cam, r_rect = _synthetic_camera(native, velo2ego)
    _write_calibration(root / "calibration", cam, r_rect, velo2ego, native)
    gen = generation_range(KITTI360_PC_RANGE, KITTI360_VOXEL_SIZE, velo2ego)
    rays = lidar_ray_directions()
    inv = np.array([LEARNING_MAP_INV[c] for c in range(len(KITTI360_CLASS_NAMES))] + [1], dtype=np.uint16)
    block = _FRAME_STRIDE * (int(synth.frames_per_scene) + 1)  # frames per scene, and one sample left out
    splits: dict[str, list[str]] = {}
    with tqdm(total=synth.num_train + synth.num_val, desc="kitti360 scenes", unit="sample",
              disable=not show_progress) as bar:
        for split in ("train", "val"):
            seqs = [sequence_name(n) for n in SSCBENCH_SPLITS[split]]
            rows: dict[str, tuple[list[str], list[str]]] = {}
            for s, scene in split_scenes(synth, split, gen, KITTI360_VOXEL_SIZE, native):
                seq, start = seqs[s % len(seqs)], block * (s // len(seqs))
                poses, cam_poses = rows.setdefault(seq, ([], []))
                seq_dir = root / "data_2d_raw" / seq
                scene = dataclasses.replace(scene, rig=[cam], native_size=native)
                grids = scene_labels_and_lidar_visibility(scene, velo2ego, KITTI360_PC_RANGE, KITTI360_VOXEL_SIZE, rays)
                for f, (synthetic_labels, seen) in enumerate(grids):
                    fid = start + _FRAME_STRIDE * f
                    lab = _FROM_SYNTHETIC[synthetic_labels]
                    raw = inv[np.where(lab == 255, len(KITTI360_CLASS_NAMES), lab)]  # ignore -> raw 1 (outlier)
                    vox = seq_dir / "voxels"
                    with atomic_path(vox / f"{fid:06d}.label") as tmp:
                        raw.astype("<u2").tofile(tmp)
                    with atomic_path(vox / f"{fid:06d}.invalid") as tmp:
                        (~seen).astype(np.uint8).tofile(tmp)
                    with atomic_path(vox / f"{fid:06d}.bin") as tmp:
                        pack_bits(seen & (synthetic_labels != EMPTY)).tofile(tmp)
                    labels = np.where(~seen & (lab == KITTI360_EMPTY_LABEL), KITTI360_IGNORE_LABEL, lab)
                    pre = root / "preprocess" / "labels" / seq
                    _save_npy(pre / f"{fid:06d}_1_1.npy", labels.astype(np.float32))
                    _save_npy(pre / f"{fid:06d}_1_8.npy", downsample_labels(labels))
                    save_image(render_view(scene, f, 0).rgb, seq_dir / "image_00" / "data_rect" / f"{fid:06d}.png")
                    e2g = scene.ego2global(f)
                    poses.append(f"{fid} {_rows(e2g[:3])}")
                    cam_poses.append(f"{fid} {_rows(e2g @ cam.cam2ego)}")
                    bar.update(1)
            for seq, (poses, cam_poses) in rows.items():
                for name, lines in (("pose.txt", poses), ("cam0_to_world.txt", cam_poses)):
                    with atomic_path(root / "data_2d_raw" / seq / name) as tmp:
                        tmp.write_text("\n".join(lines) + "\n")
            splits[split] = [q for q in seqs if q in rows]
    write_manifest(root, "kitti360", synth, {"splits": splits})
    return root
