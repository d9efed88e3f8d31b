"""The GaussianFormer / SelfOcc info-file format (the reference: GaussianFormer ``dataset/dataset.py``).

An info file is a pickle ``{'infos': {scene_token: [frame, ...]}, 'metadata': [(scene_token, idx), ...]}``
where frames of a scene are in time order and ``metadata`` lists the key frames to iterate. A frame::

    {'token': str, 'timestamp': int (us), 'scene_token': str,
     'data': {SENSOR: {'filename': path relative to the dataset root,
                       'calib': {'translation': [3], 'rotation': [w, x, y, z], 'camera_intrinsic': [3][3]},
                       'pose': {'translation': [3], 'rotation': [w, x, y, z]},   # ego pose at that sensor
                       'timestamp': int}}}

for the six cameras (``CAMERA_NAMES``) and ``LIDAR_TOP`` (no intrinsic). SurroundOcc labels live at
``<root>/<occ_dir>/<basename(data['LIDAR_TOP']['filename'])>.npy`` (:data:`OCC_DIR` by default).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from .config import DataError
from .geometry import CAMERA_NAMES

__all__ = ["INFO_NAMES", "OCC_DIR", "frame_record", "info_file", "validate_infos", "occ_path_of"]

INFO_NAMES = {"train": "nuscenes_infos_train_sweeps_occ.pkl", "val": "nuscenes_infos_val_sweeps_occ.pkl"}
OCC_DIR = "surroundocc/samples"


def info_file(root: str | os.PathLike, split: str) -> Path:
    return Path(root) / INFO_NAMES[split]


def frame_record(token: str, timestamp: int, scene_token: str, sensors: dict[str, dict]) -> dict[str, Any]:
    """One frame of an info file (see the module docstring)."""
    return {"token": token, "timestamp": int(timestamp), "scene_token": scene_token, "data": sensors}


def occ_path_of(frame: dict[str, Any], root: str | os.PathLike, occ_dir: str) -> Path:
    """SurroundOcc label file of a frame: ``<root>/<occ_dir>/<basename of LIDAR_TOP filename>.npy``."""
    return Path(root) / occ_dir / (os.path.basename(frame["data"]["LIDAR_TOP"]["filename"]) + ".npy")


def validate_infos(data: Any, path: str | os.PathLike) -> tuple[dict[str, list[dict]], list[tuple[str, int]]]:
    """Check the structure of a loaded info file; returns ``(infos, metadata)``.

    Every key frame must name the six cameras and ``LIDAR_TOP`` with file name, calib and pose;
    errors name the file and the frame.
    """
    if not isinstance(data, dict) or "infos" not in data or "metadata" not in data:
        raise DataError(f"info file {path} must hold a dict with 'infos' and 'metadata' (GaussianFormer format), "
                        f"got {type(data).__name__} with keys {sorted(data) if isinstance(data, dict) else '-'}")
    infos, metadata = data["infos"], [tuple(m) for m in data["metadata"]]
    for scene, idx in metadata:
        if scene not in infos or not 0 <= idx < len(infos[scene]):
            raise DataError(f"info file {path}: metadata entry ({scene!r}, {idx}) has no frame in 'infos'")
    for scene, frames in infos.items():
        for frame in frames:
            sensors = frame.get("data", {})
            cams = [k for k in sensors if k.startswith("CAM_")]
            if sorted(cams) != sorted(CAMERA_NAMES):
                raise DataError(f"info file {path}: sample {frame.get('token')} (scene {scene}) has {len(cams)} "
                                f"cameras {sorted(cams)}; vg3s needs exactly the six nuScenes cameras "
                                f"{list(CAMERA_NAMES)}")
            for name in (*CAMERA_NAMES, "LIDAR_TOP"):
                entry = sensors.get(name)
                need = ("translation", "rotation") + (("camera_intrinsic",) if name != "LIDAR_TOP" else ())
                if (not isinstance(entry, dict) or "filename" not in entry or "pose" not in entry
                        or any(k not in entry.get("calib", {}) for k in need)):
                    raise DataError(f"info file {path}: sample {frame.get('token')} entry {name} needs filename, "
                                    f"calib {{{', '.join(need)}}} and pose")
    return infos, metadata
