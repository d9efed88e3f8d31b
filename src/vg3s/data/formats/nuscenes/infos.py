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

:func:`validate_infos` checks every frame when the file is opened: each field must have the type and
shape above (rotations are quaternions, as the reference's ``pyquaternion.Quaternion(rotation)``
requires; a 3-vector is refused rather than broadcast), so a malformed file fails at once with a
:class:`~vg3s.data.configs.DataError` naming the file, the sample, the field, what it holds and what was
expected, not with a wrong ``lidar2img`` later.

SurroundOcc and BEVFormer write mmdet3d-style info files instead (``tools/data_converter/
nuscenes_converter.py``: ``{'infos': [sample, ...], 'metadata': {'version': ...}}``, each sample with
``token``, ``scene_token``, ``timestamp``, ``lidar_path``, ``lidar2ego_{translation,rotation}``,
``ego2global_{translation,rotation}`` and ``cams[CAM]`` with ``data_path``,
``sensor2ego_{translation,rotation}``, ``ego2global_{translation,rotation}``, ``cam_intrinsic`` and
``timestamp``). :func:`convert_mmdet3d_infos` turns one into this format
(``python -m vg3s data convert-infos``); the loader names that command when it meets one.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vg3s.data.geometry import CAMERA_NAMES
from vg3s.errors import DataError

__all__ = ["INFO_NAMES", "OCC_DIR", "frame_record", "info_file", "validate_infos", "occ_path_of",
           "is_mmdet3d_layout", "convert_mmdet3d_infos", "convert_infos_file"]

INFO_NAMES = {"train": "nuscenes_infos_train_sweeps_occ.pkl", "val": "nuscenes_infos_val_sweeps_occ.pkl"}
OCC_DIR = "surroundocc/samples"
SENSORS = (*CAMERA_NAMES, "LIDAR_TOP")
_QUAT = "a quaternion [w, x, y, z] (4 finite numbers, not all 0)"
_VEC3 = "3 finite numbers [x, y, z] in metres"
_INTRINSIC = "a 3 x 3 pinhole intrinsic [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"


def info_file(root: str | os.PathLike, split: str) -> Path:
    return Path(root) / INFO_NAMES[split]


def frame_record(token: str, timestamp: int, scene_token: str, sensors: dict[str, dict]) -> dict[str, Any]:
    """One frame of an info file (see the module docstring)."""
    return {"token": token, "timestamp": int(timestamp), "scene_token": scene_token, "data": sensors}


def occ_path_of(frame: dict[str, Any], root: str | os.PathLike, occ_dir: str) -> Path:
    """SurroundOcc label file of a frame: ``<root>/<occ_dir>/<basename of LIDAR_TOP filename>.npy``."""
    return Path(root) / occ_dir / (os.path.basename(frame["data"]["LIDAR_TOP"]["filename"]) + ".npy")


# --------------------------------------------------------------------------- field checks
def _show(value: Any) -> str:
    """A short description of a found value: its type, its shape for arrays / lists, a clipped repr."""
    shape = ""
    if isinstance(value, (list, tuple, np.ndarray)):
        try:
            shape = f" of shape {list(np.shape(value))}"
        except ValueError:  # ragged
            shape = f" of {len(value)} ragged entries"
    text = repr(value.tolist() if isinstance(value, np.ndarray) else value)
    return f"{type(value).__name__}{shape} {text[:80] + ' ...' if len(text) > 80 else text}"


_SCALARS = frozenset({int, float, np.float64, np.float32, np.int64, np.int32})


def _numbers(value: Any, shape: tuple[int, ...]) -> list | None:
    """``value`` as a nested list if it is a ``shape`` array / list of finite real numbers, else ``None``.

    Plain Python on lists (the common case): the nuScenes train split has ~200k sensor entries, and
    numpy's per-call overhead would make opening it take tens of seconds.
    """
    if isinstance(value, np.ndarray):
        ok = value.shape == shape and value.dtype.kind in "iuf" and bool(np.isfinite(value).all())
        return value.tolist() if ok else None
    if not isinstance(value, (list, tuple)) or len(value) != shape[0]:
        return None
    if len(shape) > 1:
        rows = [_numbers(v, shape[1:]) for v in value]
        return None if any(r is None for r in rows) else rows
    # a NaN or inf anywhere makes the sum non-finite
    return list(value) if set(map(type, value)) <= _SCALARS and math.isfinite(sum(value)) else None


class _Where:
    """Builds the error message of one frame: file, sample token, scene and frame index, field."""

    def __init__(self, path: str | os.PathLike, scene: Any, index: int, token: Any) -> None:
        self.prefix = f"info file {path}: sample {token} (scene {scene}, frame {index})"

    def error(self, field: str, value: Any, expected: str) -> DataError:
        return DataError(f"{self.prefix}: {field} is {_show(value)}; expected {expected}")

    def missing(self, field: str, expected: str) -> DataError:
        return DataError(f"{self.prefix}: {field} is missing; expected {expected}")


def _get(mapping: Mapping, key: str, where: _Where, field: str, expected: str) -> Any:
    if key not in mapping:
        raise where.missing(field, expected)
    return mapping[key]


def _check_pose(entry: Mapping, kind: str, where: _Where, field: str) -> None:
    """``entry[kind]`` is a dict with a 3-vector ``translation`` and a quaternion ``rotation``."""
    pose = _get(entry, kind, where, f"{field}.{kind}", "a dict with 'translation' and 'rotation'")
    if not isinstance(pose, Mapping):
        raise where.error(f"{field}.{kind}", pose, "a dict with 'translation' and 'rotation'")
    t = _get(pose, "translation", where, f"{field}.{kind}.translation", _VEC3)
    if _numbers(t, (3,)) is None:
        raise where.error(f"{field}.{kind}.translation", t, _VEC3)
    r = _get(pose, "rotation", where, f"{field}.{kind}.rotation", _QUAT)
    q = _numbers(r, (4,))
    if q is None or sum(x * x for x in q) < 1e-18:
        raise where.error(f"{field}.{kind}.rotation", r, _QUAT)


def _check_frame(frame: Any, path: str | os.PathLike, scene: Any, index: int) -> None:
    token = frame.get("token") if isinstance(frame, Mapping) else None
    where = _Where(path, scene, index, token)
    if not isinstance(frame, Mapping):
        raise where.error("the frame", frame, "a dict with 'token', 'timestamp' and 'data'")
    if not isinstance(token, str) or not token:
        raise where.error("token", token, "the sample token (a non-empty string)")
    data = _get(frame, "data", where, "data", "a dict of the six cameras and LIDAR_TOP")
    if not isinstance(data, Mapping):
        raise where.error("data", data, "a dict of the six cameras and LIDAR_TOP")
    cams = sorted(k for k in data if isinstance(k, str) and k.startswith("CAM_"))
    if cams != sorted(CAMERA_NAMES):
        raise DataError(f"{where.prefix} has {len(cams)} cameras {cams}; vg3s needs exactly the six nuScenes "
                        f"cameras {list(CAMERA_NAMES)}")
    for name in SENSORS:
        field = f"data.{name}"
        entry = _get(data, name, where, field, "a dict with filename, calib and pose")
        if not isinstance(entry, Mapping):
            raise where.error(field, entry, "a dict with filename, calib and pose")
        fn = _get(entry, "filename", where, f"{field}.filename", "a file name relative to the dataset root")
        if not isinstance(fn, str) or not fn:
            raise where.error(f"{field}.filename", fn, "a file name relative to the dataset root (a string)")
        _check_pose(entry, "calib", where, field)
        _check_pose(entry, "pose", where, field)
        if name != "LIDAR_TOP":
            k = _get(entry["calib"], "camera_intrinsic", where, f"{field}.calib.camera_intrinsic", _INTRINSIC)
            km = _numbers(k, (3, 3))
            if km is None or not (km[0][0] > 0 and km[1][1] > 0 and list(map(float, km[2])) == [0.0, 0.0, 1.0]):
                raise where.error(f"{field}.calib.camera_intrinsic", k, _INTRINSIC)


def is_mmdet3d_layout(data: Any) -> bool:
    """Whether ``data`` is an mmdet3d / BEVFormer / SurroundOcc info file (a list of samples with ``cams``)."""
    return (isinstance(data, Mapping) and isinstance(data.get("infos"), (list, tuple))
            and isinstance(data.get("metadata"), Mapping) and all(isinstance(s, Mapping) for s in data["infos"][:1])
            and (not data["infos"] or "cams" in data["infos"][0]))


def validate_infos(data: Any, path: str | os.PathLike) -> tuple[dict[str, list[dict]], list[tuple[str, int]]]:
    """Check a loaded info file field by field; returns ``(infos, metadata)``.

    Raises:
        DataError: naming the file, the sample, the field, what it holds and what was expected; for an
            mmdet3d / SurroundOcc info file, the command that converts it.
    """
    if is_mmdet3d_layout(data):
        version = data["metadata"].get("version")
        raise DataError(
            f"info file {path} is in the mmdet3d / SurroundOcc layout ('infos' is a list of {len(data['infos'])} "
            f"samples with 'cams', 'lidar2ego_rotation', ...; 'metadata' is {{'version': {version!r}}}), but vg3s "
            "reads GaussianFormer's layout ({'infos': {scene_token: [frame, ...]}, 'metadata': [(scene_token, "
            f"index), ...]}}). Convert it once with `python -m vg3s data convert-infos --input {path} --output "
            f"{Path(path).with_name(Path(path).stem + '_vg3s.pkl')}` and set data.train_info / data.val_info to "
            "the converted file")
    if not isinstance(data, Mapping) or "infos" not in data or "metadata" not in data:
        keys = sorted(map(str, data)) if isinstance(data, Mapping) else "-"
        raise DataError(f"info file {path} must hold a dict with 'infos' and 'metadata' (GaussianFormer format), "
                        f"got {type(data).__name__} with keys {keys}")
    infos, raw_meta = data["infos"], data["metadata"]
    if not isinstance(infos, Mapping):
        raise DataError(f"info file {path}: 'infos' is {_show(infos)}; expected a dict {{scene_token: [frame, ...]}}")
    if not isinstance(raw_meta, (list, tuple)):
        raise DataError(f"info file {path}: 'metadata' is {_show(raw_meta)}; expected a list of "
                        "(scene_token, frame_index) pairs")
    for scene, frames in infos.items():
        if not isinstance(frames, (list, tuple)):
            raise DataError(f"info file {path}: 'infos'[{scene!r}] is {_show(frames)}; expected the scene's list "
                            "of frames in time order")
    metadata = []
    for i, m in enumerate(raw_meta):
        ok = isinstance(m, (list, tuple)) and len(m) == 2 and isinstance(m[1], (int, np.integer)) \
            and not isinstance(m[1], bool)
        if not ok:
            raise DataError(f"info file {path}: metadata entry {i} is {_show(m)}; expected a (scene_token, "
                            "frame_index) pair")
        scene, idx = m[0], int(m[1])
        if not isinstance(scene, str) or scene not in infos or not 0 <= idx < len(infos[scene]):
            raise DataError(f"info file {path}: metadata entry {i} ({scene!r}, {idx}) has no frame in 'infos'")
        metadata.append((scene, idx))
    for scene, frames in infos.items():
        for i, frame in enumerate(frames):
            _check_frame(frame, path, scene, i)
    return dict(infos), metadata


# --------------------------------------------------------------------------- mmdet3d / SurroundOcc
def _root_relative(path: Any, token: str, field: str) -> str:
    """A nuScenes file path (``./data/nuscenes/samples/CAM_FRONT/x.jpg``) relative to the dataset root."""
    parts = Path(str(path)).parts
    starts = [i for i, p in enumerate(parts) if p in ("samples", "sweeps")]
    if not isinstance(path, (str, os.PathLike)) or not starts:
        raise DataError(f"sample {token}: {field} is {_show(path)}; expected a nuScenes file path containing "
                        "samples/ or sweeps/ (the file name is kept from there, relative to the dataset root)")
    return Path(*parts[starts[-1]:]).as_posix()


def _mm_sensor(src: Mapping, prefix: str, token: str, field: str, path_key: str) -> dict[str, Any]:
    def need(key: str) -> Any:
        if key not in src:
            raise DataError(f"sample {token}: {field}.{key} is missing (mmdet3d / SurroundOcc info layout)")
        value = src[key]
        return value.tolist() if isinstance(value, np.ndarray) else value

    calib = {"translation": need(f"{prefix}_translation"), "rotation": need(f"{prefix}_rotation")}
    if path_key == "data_path":
        calib["camera_intrinsic"] = need("cam_intrinsic")
    entry = {"filename": _root_relative(need(path_key), token, f"{field}.{path_key}"), "calib": calib,
             "pose": {"translation": need("ego2global_translation"), "rotation": need("ego2global_rotation")}}
    if "timestamp" in src:
        entry["timestamp"] = int(src["timestamp"])
    return entry


def convert_mmdet3d_infos(data: Any, path: str | os.PathLike = "<infos>") -> dict[str, Any]:
    """An mmdet3d / SurroundOcc info file (:func:`is_mmdet3d_layout`) in GaussianFormer's layout.

    Samples are grouped by ``scene_token`` and ordered by ``timestamp``; every sample becomes a key frame
    in ``metadata``. Per camera: ``calib = sensor2ego_*`` + ``cam_intrinsic``, ``pose`` = the camera's
    ``ego2global_*``; ``LIDAR_TOP``: ``calib = lidar2ego_*``, ``pose`` = the sample's ``ego2global_*`` (the
    ego pose at the LiDAR timestamp, as SurroundOcc's converter stores it). File names are kept from
    their ``samples/`` (or ``sweeps/``) component on, relative to the nuScenes root. The result passes
    :func:`validate_infos`.
    """
    if not is_mmdet3d_layout(data):
        raise DataError(f"{path} is not an mmdet3d / SurroundOcc info file: expected {{'infos': [sample, ...], "
                        "'metadata': {'version': ...}} with 'cams' in each sample")
    scenes: dict[str, list[dict]] = {}
    for n, sample in enumerate(data["infos"]):
        token = sample.get("token", f"#{n}") if isinstance(sample, Mapping) else f"#{n}"
        if not isinstance(sample, Mapping) or not isinstance(sample.get("cams"), Mapping):
            raise DataError(f"{path}: sample {token} is {_show(sample)}; expected a dict with 'cams'")
        for key in ("scene_token", "timestamp"):
            if key not in sample:
                raise DataError(f"{path}: sample {token}: {key} is missing (mmdet3d / SurroundOcc info layout)")
        sensors = {}
        for cam in CAMERA_NAMES:
            if not isinstance(sample["cams"].get(cam), Mapping):
                raise DataError(f"{path}: sample {token}: cams.{cam} is missing; vg3s needs the six nuScenes cameras "
                                f"{list(CAMERA_NAMES)}")
            sensors[cam] = _mm_sensor(sample["cams"][cam], "sensor2ego", token, f"cams.{cam}", "data_path")
        sensors["LIDAR_TOP"] = _mm_sensor(sample, "lidar2ego", token, "sample", "lidar_path")
        scenes.setdefault(sample["scene_token"], []).append(
            frame_record(token, int(sample["timestamp"]), sample["scene_token"], sensors))
    infos = {scene: sorted(frames, key=lambda f: f["timestamp"]) for scene, frames in scenes.items()}
    return {"infos": infos, "metadata": [(scene, i) for scene, frames in infos.items() for i in range(len(frames))]}


def convert_infos_file(src: str | os.PathLike, dst: str | os.PathLike) -> tuple[int, int]:
    """Convert the mmdet3d / SurroundOcc info file ``src`` into a GaussianFormer-layout file ``dst``.

    The result is validated before it is written (atomically). Returns ``(scenes, key frames)``.
    """
    from vg3s.data.files import load_pickle, save_pickle

    out = convert_mmdet3d_infos(load_pickle(src), src)
    infos, metadata = validate_infos(out, dst)
    save_pickle(out, dst)
    return len(infos), len(metadata)
