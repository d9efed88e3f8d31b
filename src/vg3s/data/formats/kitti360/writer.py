"""The synthetic world in the SSCBench-KITTI-360 layout (``python -m vg3s data generate --format kitti360``)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vg3s.data.configs import SyntheticConfig
from vg3s.data.export import (
    generation_range,
    scene_labels_and_lidar_visibility,
    split_scenes,
    synthetic_lidar2ego,
    write_manifest,
)
from vg3s.data.files import atomic_path, save_image
from vg3s.data.geometry import yaw_matrix
from vg3s.data.rays import lidar_ray_directions
from vg3s.data.render import render_view
from vg3s.data.scene import EMPTY, CameraCalib, Scene

from .calib import SSCBENCH_CAM_TO_VELO, SSCBENCH_P, rigid4
from .labels import (
    FRAME_STRIDE,
    KITTI360_CLASS_NAMES,
    KITTI360_EMPTY_LABEL,
    KITTI360_IGNORE_LABEL,
    KITTI360_IMAGE_SIZE,
    KITTI360_PC_RANGE,
    KITTI360_VOXEL_SIZE,
    LEARNING_MAP_INV,
    SSCBENCH_SPLITS,
    downsample_labels,
    pack_bits,
    sequence_name,
)

__all__ = ["write_kitti360_synthetic"]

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
    rect2ego = velo2ego @ rigid4(np.asarray(SSCBENCH_CAM_TO_VELO)) @ r4.T  # p_rect = R_rect p_unrect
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




#: SSCBench training label -> the raw id written for it; the extra last entry: ignore -> raw 1 (outlier)
_RAW_OF = np.array([LEARNING_MAP_INV[c] for c in range(len(KITTI360_CLASS_NAMES))] + [1], dtype=np.uint16)


def _write_frame(root: Path, seq: str, fid: int, scene: Scene, f: int, synthetic_labels: np.ndarray,
                 seen: np.ndarray) -> None:
    """Frame ``fid`` of sequence ``seq``: key frame ``f`` of ``scene`` with its labels ``[X, Y, Z]`` (the
    synthetic classes) and LiDAR visibility ``seen``; its voxel files, preprocessed labels and image."""
    seq_dir = root / "data_2d_raw" / seq
    lab = _FROM_SYNTHETIC[synthetic_labels]
    raw = _RAW_OF[np.where(lab == 255, len(KITTI360_CLASS_NAMES), lab)]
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


def _write_poses(root: Path, rows: dict[str, tuple[list[str], list[str]]]) -> None:
    """Each sequence's ``pose.txt`` and ``cam0_to_world.txt`` from its ``(pose, camera pose)`` lines."""
    for seq, (poses, cam_poses) in rows.items():
        for name, lines in (("pose.txt", poses), ("cam0_to_world.txt", cam_poses)):
            with atomic_path(root / "data_2d_raw" / seq / name) as tmp:
                tmp.write_text("\n".join(lines) + "\n")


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
    root = Path(root)
    native = (int(synth.native_size[0]), int(synth.native_size[1]))
    velo2ego = np.eye(4)
    velo2ego[:3, 3] = synthetic_lidar2ego()[:3, 3]
    cam, r_rect = _synthetic_camera(native, velo2ego)
    _write_calibration(root / "calibration", cam, r_rect, velo2ego, native)
    gen = generation_range(KITTI360_PC_RANGE, KITTI360_VOXEL_SIZE, velo2ego)
    rays = lidar_ray_directions()
    block = FRAME_STRIDE * (int(synth.frames_per_scene) + 1)  # frames per scene, and one sample left out
    splits: dict[str, list[str]] = {}
    with tqdm(total=synth.num_train + synth.num_val, desc="kitti360 scenes", unit="sample",
              disable=not show_progress) as bar:
        for split in ("train", "val"):
            seqs = [sequence_name(n) for n in SSCBENCH_SPLITS[split]]
            rows: dict[str, tuple[list[str], list[str]]] = {}
            for s, scene in split_scenes(synth, split, gen, KITTI360_VOXEL_SIZE, native):
                seq, start = seqs[s % len(seqs)], block * (s // len(seqs))
                poses, cam_poses = rows.setdefault(seq, ([], []))
                scene = dataclasses.replace(scene, rig=[cam], native_size=native)
                grids = scene_labels_and_lidar_visibility(scene, velo2ego, KITTI360_PC_RANGE, KITTI360_VOXEL_SIZE, rays)
                for f, (synthetic_labels, seen) in enumerate(grids):
                    fid = start + FRAME_STRIDE * f
                    _write_frame(root, seq, fid, scene, f, synthetic_labels, seen)
                    e2g = scene.ego2global(f)
                    poses.append(f"{fid} {_rows(e2g[:3])}")
                    cam_poses.append(f"{fid} {_rows(e2g @ cam.cam2ego)}")
                    bar.update(1)
            _write_poses(root, rows)
            splits[split] = [q for q in seqs if q in rows]
    write_manifest(root, "kitti360", synth, {"splits": splits})
    return root
