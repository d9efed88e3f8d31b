"""The synthetic world in the Occ3D-nuScenes layout (``python -m vg3s data generate --format occ3d``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vg3s.data.configs import SyntheticConfig
from vg3s.data.export import (
    camera_visibility,
    frame_timestamp,
    generation_range,
    scene_labels_and_lidar_visibility,
    split_scenes,
    synthetic_lidar2ego,
    write_manifest,
)
from vg3s.data.files import save_image, save_pickle
from vg3s.data.geometry import rotation_quat
from vg3s.data.rays import lidar_ray_directions
from vg3s.data.render import render_view
from vg3s.data.scene import Scene

from .infos import BEVDET_INFO_NAMES, SPARSEOCC_INFO_NAMES
from .labels import (
    LABEL_FILE,
    OCC3D_FREE_LABEL,
    OCC3D_PC_RANGE,
    OCC3D_VOXEL_SIZE,
    SPARSEOCC_GTS_DIR,
    Occ3DLabels,
    save_occ3d_labels,
)

__all__ = ["write_occ3d_synthetic"]

#: mmdet3d's annotation fields of a key frame without boxes (``nuscenes_converter._fill_trainval_infos``)
_NO_BOXES = {"gt_boxes": np.zeros((0, 7)), "gt_names": np.zeros(0, dtype="<U32"), "gt_velocity": np.zeros((0, 2)),
             "num_lidar_pts": np.zeros(0, dtype=np.int64), "num_radar_pts": np.zeros(0, dtype=np.int64),
             "valid_flag": np.zeros(0, dtype=bool)}



def _cameras(scene: Scene, frame: int, token: str, ts: int, pose: dict[str, Any], lidar2ego: np.ndarray,
             root: Path) -> dict[str, dict[str, Any]]:
    """Render key frame ``frame``'s six images under ``root`` and return their info entries (``cams``)."""
    e2g = scene.ego2global(frame)
    cams = {}
    for c, rig in enumerate(scene.rig):
        rel = f"samples/{rig.name}/{token}__{rig.name}__{ts}.png"
        save_image(render_view(scene, frame, c).rgb, root / rel)
        c2l, c2g = np.linalg.inv(lidar2ego) @ rig.cam2ego, e2g @ rig.cam2ego
        cams[rig.name] = {
            "data_path": rel, "type": rig.name, "sample_data_token": f"{token}_{rig.name}",
            "timestamp": ts, "cam_intrinsic": rig.intrinsic.copy(),
            "sensor2ego_translation": rig.cam2ego[:3, 3].tolist(),
            "sensor2ego_rotation": rotation_quat(rig.cam2ego), **pose,
            "sensor2lidar_rotation": c2l[:3, :3].copy(), "sensor2lidar_translation": c2l[:3, 3].copy(),
            # SparseOcc stores this rotation for row vectors (p_global = p_cam @ R + t): transposed
            "sensor2global_rotation": c2g[:3, :3].T.copy(),
            "sensor2global_translation": c2g[:3, 3].copy()}
    return cams


def _write_scene(scene: Scene, s: int, name: str, synth: SyntheticConfig, root: Path, rays: Any, bar: tqdm
                 ) -> list[dict[str, Any]]:
    """Write scene ``s`` (named ``name``) of a split: its labels and images; returns its info entries."""
    native = (int(synth.native_size[0]), int(synth.native_size[1]))
    lidar2ego = synthetic_lidar2ego()
    ego_grid = np.eye(4)  # Occ3D's grid frame is the ego frame
    infos = []
    grids = scene_labels_and_lidar_visibility(scene, ego_grid, OCC3D_PC_RANGE, OCC3D_VOXEL_SIZE, rays)
    for f, (sem, lidar_seen) in enumerate(grids):
        token, ts = f"{scene.token}{f:03d}", frame_timestamp(synth.seed, s, f)
        e2g = scene.ego2global(f)
        cam_seen = camera_visibility(sem != OCC3D_FREE_LABEL, scene.rig, [c.cam2ego for c in scene.rig],
                                     native, OCC3D_PC_RANGE, OCC3D_VOXEL_SIZE)
        save_occ3d_labels(root / "gts" / name / token / LABEL_FILE, Occ3DLabels(sem, lidar_seen, cam_seen))
        pose = {"ego2global_translation": e2g[:3, 3].tolist(), "ego2global_rotation": rotation_quat(e2g)}
        cams = _cameras(scene, f, token, ts, pose, lidar2ego, root)
        infos.append({
            "token": token, "timestamp": ts, "scene_token": scene.token, "scene_name": name,
            "lidar_path": f"samples/LIDAR_TOP/{token}__LIDAR_TOP__{ts}.pcd.bin", "sweeps": [],
            "cams": cams, "lidar2ego_translation": lidar2ego[:3, 3].tolist(),
            "lidar2ego_rotation": rotation_quat(lidar2ego), **pose, **_NO_BOXES, "ann_infos": ([], []),
            "occ_path": f"gts/{name}/{token}"})
        bar.update(1)
    return infos


def write_occ3d_synthetic(root: str | os.PathLike, synth: SyntheticConfig, show_progress: bool = True) -> Path:
    """Write the synthetic world in Occ3D-nuScenes layout under ``root``; returns ``root``.

    ``samples/<CAM>/<token>__<CAM>__<timestamp>.png``, ``gts/<scene_name>/<token>/labels.npz`` (and the link
    ``occ3d -> gts``, SparseOcc's label directory), the info files and ``manifest.json`` (last). One info file per
    split serves BEVDet / FlashOcc (:data:`BEVDET_INFO_NAMES`) and SparseOcc (:data:`SPARSEOCC_INFO_NAMES`, the same
    content): the cameras carry BEVDet's ``sensor2ego_*`` / ``ego2global_*``, mmdet3d's ``sensor2lidar_*`` and
    SparseOcc's ``sensor2global_*`` (``gen_sweep_info.py:28-36``); each key frame has mmdet3d's annotation fields
    (``gt_boxes [N, 7]``, ``gt_names``, ``gt_velocity [N, 2]``, ``num_lidar_pts``, ``num_radar_pts``,
    ``valid_flag``), which ``NuScenesDataset.get_ann_info`` reads when SparseOcc trains, and BEVDet's ``ann_infos``
    ``(boxes, labels)``, all with ``N = 0``: the synthetic world has no box annotations. ``sweeps`` is empty (the
    world has key frames only), so SparseOcc repeats the key frame where it would take sweeps. The labels are
    the world's in the ego grid (noise voxels are label 0, Occ3D's ``others``); ``mask_camera`` marks the voxels
    a pixel ray of the frame's six cameras crosses up to and including its first occupied voxel, ``mask_lidar``
    those the SparseOcc LiDAR rays from the scene's key-frame LiDAR positions cross (see
    :mod:`vg3s.data.export`; the synthetic labels are exact everywhere, so the camera mask is not restricted to
    the LiDAR mask).
    """
    root = Path(root)
    root = Path(root)
    gen = generation_range(OCC3D_PC_RANGE, OCC3D_VOXEL_SIZE, np.eye(4))
    native = (int(synth.native_size[0]), int(synth.native_size[1]))
    rays = lidar_ray_directions()
    scene_no = 0
    with tqdm(total=synth.num_train + synth.num_val, desc="occ3d scenes", unit="sample",
              disable=not show_progress) as bar:
        for split in ("train", "val"):
            infos = []
            for s, scene in split_scenes(synth, split, gen, OCC3D_VOXEL_SIZE, native):
                name, scene_no = f"scene-{scene_no:04d}", scene_no + 1
                infos += _write_scene(scene, s, name, synth, root, rays, bar)
            data = {"infos": infos, "metadata": {"version": "vg3s-synthetic"}}
            for names in (BEVDET_INFO_NAMES, SPARSEOCC_INFO_NAMES):
                save_pickle(data, root / names[split])
    link = root / SPARSEOCC_GTS_DIR
    if not link.is_symlink():
        link.symlink_to("gts", target_is_directory=True)
    write_manifest(root, "occ3d", synth,
                   {"info_files": BEVDET_INFO_NAMES, "sparseocc_info_files": SPARSEOCC_INFO_NAMES})
    return root
