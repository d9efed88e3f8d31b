"""Info files of a raw nuScenes root, built with ``nuscenes-devkit`` (``python -m vg3s data infos``): GaussianFormer's
layout (``data=nuscenes``) or BEVDet's (``data=occ3d_nuscenes``).

Install with ``pip install vg3s[nuscenes]``. The expected layout of a nuScenes root for vg3s::

    <root>/samples/CAM_*/...jpg             nuScenes key-frame camera images
    <root>/v1.0-trainval/*.json             nuScenes tables (only needed to build the info files)
    <root>/nuscenes_infos_train_sweeps_occ.pkl, ..._val_...   info files (this module writes them)
    <root>/surroundocc/samples/<name>.npy   SurroundOcc labels, one per key frame

The builder writes key frames only (``metadata`` lists every key frame of the split's scenes; the
official train / val scene split of ``nuscenes.utils.splits``). Per sensor it stores the file name,
calibration and the ego pose at that sensor's timestamp, exactly what the loader's ``lidar2img`` needs.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from vg3s.data.files import save_pickle
from vg3s.data.formats.occ3d.infos import BEVDET_INFO_NAMES
from vg3s.data.geometry import CAMERA_NAMES
from vg3s.errors import DataError

from .infos import INFO_NAMES, frame_record

__all__ = ["INFO_FORMATS", "build_nuscenes_infos", "bevdet_record"]

#: layouts ``build_nuscenes_infos`` writes: GaussianFormer's (``data=nuscenes``) and BEVDet's (``data=occ3d_nuscenes``)
INFO_FORMATS = ("gaussianformer", "occ3d")

_SPLITS = {"v1.0-trainval": ("train", "val"), "v1.0-mini": ("mini_train", "mini_val")}


def _devkit() -> tuple[Any, Any]:
    try:
        from nuscenes.nuscenes import NuScenes
        from nuscenes.utils import splits
    except ImportError as e:
        raise DataError("building nuScenes info files needs nuscenes-devkit: pip install 'vg3s[nuscenes]' "
                        f"({e})") from e
    return NuScenes, splits


def _sensor_entry(nusc: Any, sample_data_token: str) -> dict[str, Any]:
    sd = nusc.get("sample_data", sample_data_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    calib = {"translation": list(cs["translation"]), "rotation": list(cs["rotation"])}
    if cs.get("camera_intrinsic"):
        calib["camera_intrinsic"] = [list(r) for r in cs["camera_intrinsic"]]
    return {"filename": sd["filename"], "timestamp": sd["timestamp"], "calib": calib,
            "pose": {"translation": list(pose["translation"]), "rotation": list(pose["rotation"])}}


def bevdet_record(frame: dict[str, Any], scene_name: str) -> dict[str, Any]:
    """One GaussianFormer frame record (:func:`~.infos.frame_record`) as a BEVDet / Occ3D info entry
    (mmdet3d's ``nuscenes_converter`` fields plus ``scene_name`` and ``occ_path = gts/<scene>/<token>``): the LiDAR's
    calibration and ego pose at the sample, and per camera its file, intrinsic, calibration and ego pose."""
    lidar = frame["data"]["LIDAR_TOP"]

    def pose(entry: dict, key: str, prefix: str) -> dict[str, Any]:
        return {f"{prefix}_translation": list(entry[key]["translation"]),
                f"{prefix}_rotation": list(entry[key]["rotation"])}

    cams = {name: {"data_path": frame["data"][name]["filename"], "type": name,
                   "timestamp": frame["data"][name]["timestamp"],
                   "cam_intrinsic": [list(r) for r in frame["data"][name]["calib"]["camera_intrinsic"]],
                   **pose(frame["data"][name], "calib", "sensor2ego"),
                   **pose(frame["data"][name], "pose", "ego2global")}
            for name in CAMERA_NAMES}
    return {"token": frame["token"], "timestamp": frame["timestamp"], "scene_token": frame["scene_token"],
            "scene_name": scene_name, "lidar_path": lidar["filename"], **pose(lidar, "calib", "lidar2ego"),
            **pose(lidar, "pose", "ego2global"), "cams": cams, "occ_path": f"gts/{scene_name}/{frame['token']}"}


def build_nuscenes_infos(root: str | os.PathLike, version: str = "v1.0-trainval",
                         out_dir: str | os.PathLike | None = None, fmt: str = "gaussianformer") -> dict[str, Path]:
    """Write the train / val info files of ``root``; returns ``{split: path}``.

    ``fmt="gaussianformer"``: ``nuscenes_infos_{train,val}_sweeps_occ.pkl`` (``data=nuscenes``); ``fmt="occ3d"``: the
    BEVDet pickles ``bevdetv2-nuscenes_infos_{train,val}.pkl`` of ``data=occ3d_nuscenes``, one entry per key frame
    (:func:`bevdet_record`; Occ3D's labels go to ``<root>/gts/``).
    """
    if fmt not in INFO_FORMATS:
        raise DataError(f"unknown info format {fmt!r}; use one of {INFO_FORMATS}")
    root = Path(root)
    if not (root / version).is_dir():
        raise DataError(f"nuScenes tables {root / version} not found; pass the nuScenes root that holds "
                        f"{version}/ and samples/ (or --version v1.0-mini)")
    if version not in _SPLITS:
        raise DataError(f"unsupported nuScenes version {version!r}; use one of {sorted(_SPLITS)}")
    NuScenes, splits = _devkit()
    nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
    out = Path(out_dir) if out_dir is not None else root
    paths = {}
    for split, attr in zip(("train", "val"), _SPLITS[version]):
        names = set(getattr(splits, attr))
        infos: dict[str, list[dict]] = {}
        metadata: list[tuple[str, int]] = []
        entries: list[dict] = []  # the BEVDet layout
        for scene in nusc.scene:
            if scene["name"] not in names:
                continue
            frames, token = [], scene["first_sample_token"]
            while token:
                sample = nusc.get("sample", token)
                sensors = {name: _sensor_entry(nusc, sample["data"][name]) for name in (*CAMERA_NAMES, "LIDAR_TOP")}
                frames.append(frame_record(sample["token"], sample["timestamp"], scene["token"], sensors))
                entries.append(bevdet_record(frames[-1], scene["name"]))
                token = sample["next"]
            infos[scene["token"]] = frames
            metadata += [(scene["token"], i) for i in range(len(frames))]
        if fmt == "occ3d":
            paths[split] = out / BEVDET_INFO_NAMES[split]
            save_pickle({"infos": entries, "metadata": {"version": version}}, paths[split])
            continue
        paths[split] = out / INFO_NAMES[split]
        save_pickle({"infos": infos, "metadata": metadata}, paths[split])
    return paths
