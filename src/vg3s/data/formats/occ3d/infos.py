"""Occ3D-nuScenes info files: BEVDet-style pickles, and the key frames they describe.

Info files are the BEVDet / FlashOcc pickles (mmdet3d's ``nuscenes_converter`` plus ``occ_path``):
``{'infos': [info, ...], 'metadata': {'version': ...}}`` with per key frame ``token``, ``timestamp`` (us),
``scene_token``, ``scene_name``, ``lidar2ego_{translation,rotation}``, ``ego2global_{translation,rotation}``
(quaternions ``w, x, y, z``), ``occ_path`` (the label *directory* ``.../gts/<scene>/<token>``) and ``cams``:
``{CAM_*: {data_path, cam_intrinsic [3, 3], sensor2ego_{translation,rotation},
ego2global_{translation,rotation} (the ego pose at that camera's timestamp), sensor2lidar_{rotation,translation},
timestamp, ...}}``. The Occ3D challenge's pickles name the label *file* ``occ_gt_path`` (relative to the
root) instead. SparseOcc's pickles (``gen_sweep_info.py:58-63`` deletes the cameras' ``sensor2ego_*`` /
``ego2global_*``) carry neither a label path nor ``scene_name``: SparseOcc projects with ``sensor2lidar_*``
(``loaders/nuscenes_occ_dataset.py:93-103``) and finds each token's scene by globbing
``<occ_gt_root>/*/*/*.npz`` (``nuscenes_occ_dataset.py:25-33``); vg3s does the same (``gts_dir``). All three are
accepted.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vg3s.data.files import load_pickle
from vg3s.data.geometry import CAMERA_NAMES, rigid
from vg3s.errors import DataError

from .labels import LABEL_FILE, Occ3DLabels, load_occ3d_labels

__all__ = ["BEVDET_INFO_NAMES", "SPARSEOCC_INFO_NAMES", "load_bevdet_infos", "Occ3DFrame", "occ3d_frames"]

#: BEVDet's ``tools/create_data_bevdet.py`` info-file names (``extra_tag = 'bevdetv2-nuscenes'``), the Occ3D layout
BEVDET_INFO_NAMES = {"train": "bevdetv2-nuscenes_infos_train.pkl", "val": "bevdetv2-nuscenes_infos_val.pkl"}
#: SparseOcc's info files (``configs/r50_nuimg_704x256_8f.py`` ``ann_file``, written by ``gen_sweep_info.py:90-94``)
SPARSEOCC_INFO_NAMES = {"train": "nuscenes_infos_train_sweep.pkl", "val": "nuscenes_infos_val_sweep.pkl"}

_INFO_KEYS = ("token", "timestamp", "cams", "lidar2ego_translation", "lidar2ego_rotation", "ego2global_translation",
              "ego2global_rotation")
_CAM_KEYS = ("data_path", "cam_intrinsic")
#: a camera's pose: BEVDet's (camera -> its own ego pose -> global) or SparseOcc's (camera -> the key frame's LiDAR)
_BEVDET_CAM_POSE = ("sensor2ego_translation", "sensor2ego_rotation", "ego2global_translation", "ego2global_rotation")
_SPARSEOCC_CAM_POSE = ("sensor2lidar_rotation", "sensor2lidar_translation")


def load_bevdet_infos(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The ``infos`` of a BEVDet / Occ3D-challenge info pickle, read with the restricted unpickler."""
    data = load_pickle(path)
    infos = data.get("infos") if isinstance(data, dict) else None
    if not isinstance(infos, list):
        raise DataError(f"info file {path} must hold a dict with an 'infos' list (BEVDet / mmdet3d format), got "
                        f"{type(data).__name__}{' with keys ' + str(sorted(data)) if isinstance(data, dict) else ''}")
    return infos


@dataclass(frozen=True)
class Occ3DFrame:
    """A key frame mapped to what vg3s needs.

    Attributes:
        image_files: the six camera images in ``CAMERA_NAMES`` order.
        intrinsics: ``[6, 3, 3]``; cam2global: ``[6, 4, 4]`` camera -> global (BEVDet: ``ego2global @ sensor2ego``
            with the ego pose at the camera's timestamp; SparseOcc: ``ego2global @ lidar2ego @ sensor2lidar``).
        lidar2ego / ego2global: ``[4, 4]`` of the key frame (ego pose at the LiDAR timestamp: the label frame).
        ego2img: ``[6, 4, 4]`` label (ego) frame -> pixels, ``ego2img @ [x, y, z, 1] = [u d, v d, d, 1]``.
        lidar2img: ``[6, 4, 4]`` LiDAR frame -> pixels.
        label_file: the sample's ``labels.npz``.
    """

    token: str
    scene_name: str
    timestamp: int
    image_files: tuple[Path, ...]
    intrinsics: np.ndarray
    cam2global: np.ndarray
    lidar2ego: np.ndarray
    ego2global: np.ndarray
    ego2img: np.ndarray
    lidar2img: np.ndarray
    label_file: Path

    def load_labels(self) -> Occ3DLabels:
        return load_occ3d_labels(self.label_file, self.token)


def _reroot(p: str, root: Path, anchor: str) -> Path:
    """An info path under ``root``: as is if it exists, else relative to ``root``, else re-rooted at ``anchor``.

    Info pickles store the path they were built with (BEVDet: ``./data/nuscenes/samples/...``), so the part
    from the anchor directory (``samples``, ``gts``) on is joined to the dataset root.
    """
    q = Path(p)
    if q.is_absolute() and q.exists():
        return q
    if (root / q).exists() or anchor not in q.parts:
        return root / q
    return root.joinpath(*q.parts[q.parts.index(anchor):])


def _vector(info: Mapping, key: str, n: int, where: str) -> np.ndarray:
    try:
        a = np.asarray(info[key], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        a = None
    if a is None or a.shape != (n,) or not np.all(np.isfinite(a)):
        raise DataError(f"{where}: '{key}' must be {n} finite numbers, got {info.get(key)!r}")
    return a


def _pose(info: Mapping, prefix: str, where: str) -> dict[str, list[float]]:
    return {"translation": _vector(info, f"{prefix}_translation", 3, where).tolist(),
            "rotation": _vector(info, f"{prefix}_rotation", 4, where).tolist()}


class _SceneIndex:
    """token -> scene name from the label tree ``<root>/<gts_dir>/<scene>/<token>/labels.npz`` (globbed once, when
    an info entry lacks ``scene_name``: SparseOcc's ``NuSceneOcc.__init__``, ``nuscenes_occ_dataset.py:25-33``)."""

    def __init__(self, gts: Path) -> None:
        self.gts = gts
        self._scenes: dict[str, str] | None = None

    def scene(self, token: str, where: str) -> str:
        if self._scenes is None:
            self._scenes = {p.parent.name: p.parent.parent.name for p in self.gts.glob(f"*/*/{LABEL_FILE}")}
        if token not in self._scenes:
            raise DataError(f"{where}: no 'scene_name', and no {self.gts}/<scene>/{token}/{LABEL_FILE} to find it by "
                            f"({len(self._scenes)} label files found there); check data.gts_dir (SparseOcc keeps the "
                            "labels in data/nuscenes/occ3d: data.gts_dir=occ3d)")
        return self._scenes[token]


def _label_file(info: Mapping, root: Path, scenes: _SceneIndex | None, where: str) -> tuple[Path, str]:
    """``(labels.npz, scene_name)`` of an info entry (BEVDet ``occ_path``, challenge ``occ_gt_path``, or
    SparseOcc's ``<gts_dir>/<scene_name>/<token>``, the scene from the info or the label tree)."""
    token = str(info["token"])
    scene = info.get("scene_name")
    if scenes is not None:
        scene = str(scene) if scene is not None else scenes.scene(token, where)
        return scenes.gts / scene / token / LABEL_FILE, scene
    if "occ_path" in info:
        d = _reroot(str(info["occ_path"]), root, "gts")
        return d / LABEL_FILE, str(scene if scene is not None else d.parent.name)
    if "occ_gt_path" in info:
        f = _reroot(str(info["occ_gt_path"]), root, "gts")
        return f, str(scene if scene is not None else f.parent.parent.name)
    raise DataError(f"{where} has neither 'occ_path' (BEVDet) nor 'occ_gt_path' (Occ3D challenge); set the label "
                    "directory (data.gts_dir: SparseOcc's info files name no label path, its labels are in "
                    "data/nuscenes/occ3d: data.gts_dir=occ3d) or rebuild the info file with its occupancy paths")


def _matrix3(cam: Mapping, key: str, where: str) -> np.ndarray:
    try:
        m = np.asarray(cam[key], dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise DataError(f"{where}: '{key}' must be a 3 x 3 rotation matrix, got {cam[key]!r}")
    return m


def _cam2global(cam: Mapping, key2global: np.ndarray, where: str) -> np.ndarray:
    """``[4, 4]`` camera -> global of one camera entry; ``key2global``: the key frame's LiDAR -> global.

    BEVDet's entries give the camera's own ego pose (``sensor2ego_*``, ``ego2global_*``, quaternions); SparseOcc's
    only ``sensor2lidar_rotation`` (a column-vector matrix: ``p_lidar = R p_cam + t``, mmdet3d's converter) and
    ``sensor2lidar_translation``, which already hold the ego motion between the LiDAR and the camera timestamps.
    """
    if all(k in cam for k in _BEVDET_CAM_POSE):
        c2e, e2g = _pose(cam, "sensor2ego", where), _pose(cam, "ego2global", where)
        return rigid(e2g["rotation"], e2g["translation"]) @ rigid(c2e["rotation"], c2e["translation"])
    if all(k in cam for k in _SPARSEOCC_CAM_POSE):
        c2l = np.eye(4)
        c2l[:3, :3] = _matrix3(cam, "sensor2lidar_rotation", where)
        c2l[:3, 3] = _vector(cam, "sensor2lidar_translation", 3, where)
        return key2global @ c2l
    raise DataError(f"{where} needs its pose: {list(_BEVDET_CAM_POSE)} (BEVDet / mmdet3d) or "
                    f"{list(_SPARSEOCC_CAM_POSE)} (SparseOcc)")


def occ3d_frames(infos: Sequence[Mapping[str, Any]], root: str | os.PathLike, gts_dir: str | None = None,
                 source: str = "info file") -> list[Occ3DFrame]:
    """Map BEVDet-style info entries to :class:`Occ3DFrame` s, sorted by scene and timestamp.

    Args:
        infos: the entries (:func:`load_bevdet_infos`).
        root: the dataset root that image / label paths are re-rooted under (see :func:`_reroot`).
        gts_dir: if given, labels are read from ``<root>/<gts_dir>/<scene_name>/<token>/labels.npz`` (SparseOcc)
            instead of the info's own paths; an entry without ``scene_name`` finds its scene in that tree.
        source: named in error messages (the info file).
    """
    root = Path(root)
    scenes = _SceneIndex(root / gts_dir) if gts_dir is not None else None
    frames = []
    for n, info in enumerate(infos):
        if not isinstance(info, Mapping):
            raise DataError(f"{source}: entry {n} is a {type(info).__name__}, not a dict")
        where = f"{source}: sample {info.get('token', f'#{n}')}"
        missing = [k for k in _INFO_KEYS if k not in info]
        if missing:
            raise DataError(f"{where} lacks {missing} (BEVDet / mmdet3d nuScenes info format)")
        try:
            timestamp = int(info["timestamp"])
        except (TypeError, ValueError):
            raise DataError(f"{where}: 'timestamp' must be an integer (microseconds), got "
                            f"{info['timestamp']!r}") from None
        cams = info["cams"]
        if not isinstance(cams, Mapping) or sorted(cams) != sorted(CAMERA_NAMES):
            raise DataError(f"{where} has cameras {sorted(cams) if isinstance(cams, Mapping) else cams!r}; Occ3D-"
                            f"nuScenes needs the six cameras {list(CAMERA_NAMES)}")
        ego_pose, l2e_pose = _pose(info, "ego2global", where), _pose(info, "lidar2ego", where)
        ego2global = rigid(ego_pose["rotation"], ego_pose["translation"])
        lidar2ego = rigid(l2e_pose["rotation"], l2e_pose["translation"])
        files, ks, c2g = [], [], []
        for name in CAMERA_NAMES:
            cam, cw = cams[name], f"{where} camera {name}"
            if not isinstance(cam, Mapping) or any(k not in cam for k in _CAM_KEYS):
                raise DataError(f"{cw} needs {list(_CAM_KEYS)}")
            try:
                k = np.asarray(cam["cam_intrinsic"], dtype=np.float64)
            except (TypeError, ValueError):
                k = np.zeros(0)
            if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
                raise DataError(f"{cw}: 'cam_intrinsic' must be a 3 x 3 matrix with positive focal lengths, got "
                                f"{cam['cam_intrinsic']!r}")
            files.append(_reroot(str(cam["data_path"]), root, "samples"))
            ks.append(k)
            c2g.append(_cam2global(cam, ego2global @ lidar2ego, cw))
        label_file, scene = _label_file(info, root, scenes, where)
        k4 = np.tile(np.eye(4), (len(ks), 1, 1))
        k4[:, :3, :3] = ks
        ego2img = k4 @ np.linalg.inv(np.stack(c2g)) @ ego2global
        frames.append(Occ3DFrame(
            token=str(info["token"]), scene_name=scene, timestamp=timestamp, image_files=tuple(files),
            intrinsics=np.stack(ks), cam2global=np.stack(c2g), lidar2ego=lidar2ego, ego2global=ego2global,
            ego2img=ego2img, lidar2img=ego2img @ lidar2ego, label_file=label_file))
    return sorted(frames, key=lambda f: (f.scene_name, f.timestamp))

