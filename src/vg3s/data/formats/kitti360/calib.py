"""SSCBench-KITTI-360 calibration and poses: the front-left camera model.

A root laid out as SSCBench's README shows it (``dataset/KITTI-360/README.md:14-74``) has no ``calibration/``:
the benchmark's baseline carries its own (MonoScene ``kitti_360_dataset.py:247-301``: :data:`SSCBENCH_P`,
:data:`SSCBENCH_CAM_TO_VELO`), which vg3s then uses; a root with KITTI-360's ``calibration/`` uses those files.
Calibration text lines that are not numbers (``calib_time: 09-Jan-2012 ...``) are skipped, as the devkit's
``readVariable`` reads only the keys it asks for.

The camera model is the benchmark's by default: a Velodyne point
``p`` goes to pixels as ``K @ inv(T_cam0_to_velo) @ p`` with ``K = P_rect_00[:, :3]`` (MonoScene
``kitti_360_dataset.py:70-73,286-300``, no ``R_rect_00``). ``apply_r_rect=True`` gives KITTI-360's devkit's
``K @ R_rect_00 @ inv(T_cam0_to_velo) @ p`` (``TrVeloToRect``) instead; with KITTI-360's 0.4 degree ``R_rect_00`` the
two differ by up to about 7 px.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vg3s.errors import DataError

from .labels import KITTI360_IMAGE_SIZE

__all__ = ["SSCBENCH_P", "SSCBENCH_CAM_TO_VELO", "rigid4", "read_perspective", "read_cam_to_velo",
           "read_cam_to_pose", "read_poses", "Kitti360Calib", "load_kitti360_calib"]

#: the calibration SSCBench's baseline projects with (MonoScene ``kitti_360_dataset.py:253-285``, KITTI-360's
#: ``P_rect_00`` and ``calib_cam_to_velo.txt``): ``[3, 4]`` rectified projection and unrectified camera 0 -> Velodyne
SSCBENCH_P = ((552.554261, 0.0, 682.049453, 0.0), (0.0, 552.554261, 238.769549, 0.0), (0.0, 0.0, 1.0, 0.0))
SSCBENCH_CAM_TO_VELO = ((0.04307104361, -0.08829286498, 0.995162929, 0.8043914418),
                        (-0.999004371, 0.007784614041, 0.04392796942, 0.2993489574),
                        (-0.01162548558, -0.9960641394, -0.08786966659, -0.1770225824))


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


def rigid4(m34: np.ndarray) -> np.ndarray:
    """``[4, 4]`` of a ``[3, 4]`` rigid transform (its last row ``0 0 0 1``)."""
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
    return rigid4(v.reshape(3, 4))


def read_cam_to_pose(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``calib_cam_to_pose.txt``: ``{'image_00' .. : [4, 4]}`` camera to the GPS / IMU (pose) frame."""
    path = Path(path)
    values = _read_keyed(path, "calib_cam_to_pose.txt")
    return {k: rigid4(_matrix(values, k, 3, 4, path)) for k in sorted(values) if k.startswith("image_")}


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
        poses[int(v[0])] = rigid4(v[1:13].reshape(3, 4)) if v.size == 13 else v[1:].reshape(4, 4)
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
        return Kitti360Calib(p[:, :3], None, rigid4(np.asarray(SSCBENCH_CAM_TO_VELO)), KITTI360_IMAGE_SIZE, None,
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

