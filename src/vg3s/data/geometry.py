"""Rigid transforms, quaternions and the camera projection of the info files (numpy, float64).

``lidar2img`` follows GaussianFormer's ``dataset/dataset.py`` + ``dataset/utils.py`` (the reference):
``lidar2img = inv(ego2global_cam @ cam2ego @ inv(K4)) @ (ego2global_lidar @ lidar2ego)`` with ``K4``
the 3 x 3 intrinsic padded to 4 x 4, so ``lidar2img @ [x, y, z, 1] = [u d, v d, d, 1]``. Quaternions
are ``(w, x, y, z)`` as in nuScenes / pyquaternion. Pixel ``(i, j)`` covers ``[i, i + 1) x [j, j + 1)``,
so its centre is at ``(i + 0.5, j + 0.5)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "CAMERA_NAMES", "quat_to_matrix", "matrix_to_quat", "rotation_quat", "yaw_matrix", "rigid", "sensor_to_global",
    "lidar2img_from_info", "project",
]

#: nuScenes camera order used everywhere in vg3s
CAMERA_NAMES = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def quat_to_matrix(q: Any) -> np.ndarray:
    """Rotation ``[3, 3]`` of a quaternion ``(w, x, y, z)`` (normalised first, like pyquaternion)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(np.asarray(q, dtype=np.float64))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation ``[3, 3]`` (Shepperd's method)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0] * 4
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    return q if q[0] >= 0 else -q


def rotation_quat(m: np.ndarray) -> list[float]:
    """The rotation of a ``[4, 4]`` transform as an info file stores it: ``[w, x, y, z]`` Python floats."""
    return [float(x) for x in matrix_to_quat(m[:3, :3])]


def yaw_matrix(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (radians)."""
    cz, sz, cy, sy, cx, sx = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


def rigid(rotation: Any, translation: Any) -> np.ndarray:
    """``[4, 4]`` transform from a quaternion ``(w, x, y, z)`` and a translation ``[3]``.

    Anything else raises a :class:`ValueError` (numpy would broadcast a 3-vector rotation into a
    degenerate matrix); info files are checked field by field before this (:mod:`vg3s.data.formats.nuscenes.infos`).
    """
    rot, t = np.asarray(rotation, dtype=np.float64), np.asarray(translation, dtype=np.float64)
    if rot.shape != (4,) or t.shape != (3,):
        raise ValueError(f"rigid: expected a quaternion [4] and a translation [3], got {rot.shape} and {t.shape}")
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(rot)
    m[:3, 3] = t
    return m


def sensor_to_global(sensor: Mapping[str, Any]) -> np.ndarray:
    """``ego2global @ sensor2ego`` of one ``info['data'][SENSOR]`` entry (its ``calib`` and ``pose``)."""
    calib, pose = sensor["calib"], sensor["pose"]
    return rigid(pose["rotation"], pose["translation"]) @ rigid(calib["rotation"], calib["translation"])


def lidar2img_from_info(cam: Mapping[str, Any], lidar: Mapping[str, Any]) -> np.ndarray:
    """``[4, 4]`` projection from the LiDAR frame of ``lidar`` to pixels of ``cam`` (the reference formula)."""
    k4 = np.eye(4)
    k4[:3, :3] = np.asarray(cam["calib"]["camera_intrinsic"], dtype=np.float64)
    img2global = sensor_to_global(cam) @ np.linalg.inv(k4)
    return np.linalg.inv(img2global) @ sensor_to_global(lidar)


def project(lidar2img: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``[..., 2]`` (u, v) and depths ``[...]`` of points ``[..., 3]`` under ``lidar2img [4, 4]``."""
    p = points @ lidar2img[:3, :3].T + lidar2img[:3, 3]
    d = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[..., :2] / d[..., None]
    return uv, d
