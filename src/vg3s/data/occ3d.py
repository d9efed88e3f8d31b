"""Occ3D-nuScenes: label files, BEVDet-style info pickles, and the synthetic world in that layout.

Format (docs/dataset-formats.md has the sources): labels live at ``gts/<scene_name>/<sample_token>/labels.npz``
(``np.savez_compressed``) with three ``uint8`` arrays of shape ``[200, 200, 16]`` indexed ``[x, y, z]``:
``semantics`` (0 others, 1 barrier ... 16 vegetation, 17 free: the nuScenes-lidarseg classes) and the 0 / 1
masks ``mask_lidar`` and ``mask_camera``. The grid is in the **ego** frame of the key frame (the ego pose at
the LiDAR timestamp), x forward / y left / z up, over ``[-40, -40, -1, 40, 40, 5.4]`` m with 0.4 m voxels, so
voxel ``[i, j, k]`` has its centre at ``(-40 + 0.4 (i + 0.5), -40 + 0.4 (j + 0.5), -1 + 0.4 (k + 0.5))``.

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

import io
import os
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vg3s.errors import DataError
from vg3s.occupancy.rayiou import lidar_ray_directions, scene_ray_origins

from .configs import SyntheticConfig
from .dataset import MultiViewDataset
from .export import (
    camera_visibility,
    frame_timestamp,
    generation_range,
    scene_labels_and_lidar_visibility,
    split_scenes,
    synthetic_lidar2ego,
    write_manifest,
)
from .files import atomic_path, load_pickle, save_image, save_pickle
from .geometry import CAMERA_NAMES, matrix_to_quat, rigid
from .labels import LabelSpec
from .nuscenes import BEVDET_INFO_NAMES, SURROUNDOCC_LABELS
from .render import render_view

__all__ = [
    "OCC3D_CLASS_NAMES", "OCC3D_FREE_LABEL", "OCC3D_PC_RANGE", "OCC3D_VOXEL_SIZE", "OCC3D_SHAPE", "LABEL_KEYS",
    "BEVDET_INFO_NAMES", "SPARSEOCC_INFO_NAMES", "SPARSEOCC_GTS_DIR", "OCC3D_LABELS", "Occ3DLabels", "Occ3DDataset",
    "Occ3DFrame", "load_occ3d_labels",
    "save_occ3d_labels", "load_bevdet_infos",
    "occ3d_frames", "occ3d_ray_origins", "write_occ3d_synthetic",
]

#: labels 0..17 (SparseOcc / BEVDet ``occ_class_names``)
OCC3D_CLASS_NAMES = (
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain", "manmade",
    "vegetation", "free",
)
OCC3D_FREE_LABEL = 17
OCC3D_PC_RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
OCC3D_VOXEL_SIZE = 0.4
OCC3D_SHAPE = (200, 200, 16)
LABEL_KEYS = ("semantics", "mask_lidar", "mask_camera")
LABEL_FILE = "labels.npz"
#: SparseOcc's info files (``configs/r50_nuimg_704x256_8f.py`` ``ann_file``, written by ``gen_sweep_info.py:90-94``)
SPARSEOCC_INFO_NAMES = {"train": "nuscenes_infos_train_sweep.pkl", "val": "nuscenes_infos_val_sweep.pkl"}
#: SparseOcc's label directory under the data root: its evaluation picks the class names by this directory's name
#: (``loaders/nuscenes_occ_dataset.py:139-145``)
SPARSEOCC_GTS_DIR = "occ3d"
#: the ``occ3d_nuscenes`` plugin's labels: the 17 non-free classes count for mIoU (inside the camera mask), free is
#: the empty label; no class is ignored. Colours: the nuScenes classes' (the paper's), ``others`` dark grey.
#: Uniform CE weights, as BEVDet-occ / FlashOcc train Occ3D (``class_balance=False``). A class absent from the
#: ground truth is left out of mIoU (NaN), as Occ3D's ``Metric_mIoU`` (SparseOcc ``loaders/old_metrics.py:107,153``).
OCC3D_LABELS = LabelSpec(
    name="occ3d-nuscenes",
    class_names=OCC3D_CLASS_NAMES,
    colors=((64, 64, 64), *SURROUNDOCC_LABELS.colors[1:]),
    short_names=("others", *SURROUNDOCC_LABELS.short_names[1:-1], "free"),
    camera_names=CAMERA_NAMES,
    extra_metrics=("rayiou",),
    absent_iou="nan",
)


@dataclass(frozen=True)
class Occ3DLabels:
    """One sample's labels: ``semantics [X, Y, Z]`` uint8 (0..17) and the ``mask_lidar`` / ``mask_camera``
    bool masks (True = observed)."""

    semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray


def load_occ3d_labels(path: str | os.PathLike, sample: str = "?", shape: tuple[int, int, int] = OCC3D_SHAPE
                      ) -> Occ3DLabels:
    """Read a ``labels.npz``; a missing / corrupt file, a missing key, a wrong shape, dtype or value raises
    :class:`DataError` naming the sample, the file and the field."""
    path = Path(path)
    where = f"sample {sample}: Occ3D labels {path}"
    if not path.is_file():
        raise DataError(f"{where} do not exist; Occ3D keeps them at gts/<scene_name>/<sample_token>/labels.npz "
                        "(check data.root and the info file's occ_path)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in LABEL_KEYS if k not in npz.files]
            if missing:
                raise DataError(f"{where} lack the field(s) {missing}; found {sorted(npz.files)}, expected "
                                f"{list(LABEL_KEYS)}")
            arrays = {k: npz[k] for k in LABEL_KEYS}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise DataError(f"{where} are corrupt or not an .npz archive ({type(e).__name__}: {e}); re-download "
                        "the file") from e
    for key, a in arrays.items():
        if a.shape != tuple(shape):
            raise DataError(f"{where}: field '{key}' has shape {list(a.shape)}, expected {list(shape)}")
        if a.dtype not in (np.uint8, np.bool_):
            raise DataError(f"{where}: field '{key}' has dtype {a.dtype}, expected uint8")
    sem = arrays["semantics"]
    if sem.dtype != np.uint8 or int(sem.max(initial=0)) > OCC3D_FREE_LABEL:
        raise DataError(f"{where}: field 'semantics' must be uint8 labels 0..{OCC3D_FREE_LABEL}, found dtype "
                        f"{sem.dtype} with max {int(sem.max(initial=0))}")
    for key in LABEL_KEYS[1:]:
        if int(arrays[key].max(initial=0)) > 1:
            raise DataError(f"{where}: field '{key}' must be a 0 / 1 mask, found value {int(arrays[key].max())}")
    return Occ3DLabels(sem, arrays["mask_lidar"].astype(bool), arrays["mask_camera"].astype(bool))


def save_occ3d_labels(path: str | os.PathLike, labels: Occ3DLabels) -> None:
    """Atomically write a ``labels.npz`` as Occ3D ships it (compressed, three uint8 arrays)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, semantics=labels.semantics.astype(np.uint8),
                        mask_lidar=labels.mask_lidar.astype(np.uint8), mask_camera=labels.mask_camera.astype(np.uint8))
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())


# --------------------------------------------------------------------------- info files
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


def occ3d_ray_origins(frames: Sequence[Occ3DFrame], index: int) -> np.ndarray:
    """RayIoU origins ``[T, 3]`` of ``frames[index]``: the LiDAR positions of its scene's key frames in its ego
    frame, as SparseOcc's ``EgoPoseDataset`` (:func:`vg3s.occupancy.rayiou.scene_ray_origins`)."""
    scene = [f for f in frames if f.scene_name == frames[index].scene_name]
    ref = next(i for i, f in enumerate(scene) if f is frames[index])
    return scene_ray_origins(np.stack([f.ego2global for f in scene]), np.stack([f.lidar2ego for f in scene]), ref)


def _frame_to_image(frame: Occ3DFrame, ego2global_now: np.ndarray) -> np.ndarray:
    """``[6, 4, 4]``: the label (ego) frame of the key frame with pose ``ego2global_now`` -> pixels of ``frame``'s
    images (``ego2img @ inv(ego2global) @ ego2global_now``)."""
    return frame.ego2img @ np.linalg.inv(frame.ego2global) @ ego2global_now


class Occ3DDataset(MultiViewDataset):
    """Occ3D-nuScenes samples: the six cameras (``num_frames`` key frames) and ``labels.npz``.

    Items follow :mod:`vg3s.data.dataset`: ``lidar2img`` maps the key frame's ego frame (the label grid's) to
    pixels, ``occupancy`` is ``semantics``, ``mask`` is ``mask_camera`` when ``camera_mask`` is set, and
    ``meta["ray_origins"]`` holds the RayIoU origins (:func:`occ3d_ray_origins`) when ``ray_origins`` is set.
    Earlier frames of a scene are projected with both ego poses, as :class:`~vg3s.data.dataset.OccupancyDataset`
    does; the first key frame of a scene is repeated at its start.

    Args:
        root: the dataset root; info_file: a BEVDet info pickle (relative to ``root`` or absolute).
        gts_dir: see :class:`~vg3s.data.datasets.Occ3DDataConfig`.
        camera_mask / ray_origins: see above.
        grid, image_size, num_frames, photometric, flip, seed: see :class:`~vg3s.data.dataset.MultiViewDataset`.
    """

    def __init__(self, root: str | os.PathLike, info_file: str | os.PathLike, grid, image_size=None,
                 num_frames: int = 1, photometric: bool = False, flip: bool = False, seed: int = 0,
                 gts_dir: str | None = None, camera_mask: bool = True, ray_origins: bool = False) -> None:
        super().__init__(root, grid, OCC3D_LABELS, image_size, num_frames, photometric, flip, seed)
        if tuple(grid.shape) != OCC3D_SHAPE:
            raise DataError(f"data.grid gives {list(grid.shape)} voxels, but Occ3D-nuScenes labels are "
                            f"{list(OCC3D_SHAPE)} over {list(OCC3D_PC_RANGE)} m; keep data.grid's default")
        path = Path(info_file) if Path(info_file).is_absolute() else self.root / info_file
        if not path.is_file():
            raise DataError(f"Occ3D info file {path} does not exist; build it with `python -m vg3s data infos "
                            "--format occ3d --root ...` (or write the synthetic world with `python -m vg3s data "
                            "generate --format occ3d`)")
        self.frames = occ3d_frames(load_bevdet_infos(path), self.root, gts_dir, source=f"info file {path}")
        if not self.frames:
            raise DataError(f"info file {path} lists no samples")
        self.camera_mask, self.ray_origins = bool(camera_mask), bool(ray_origins)
        self._set_native_size(self.frames[0].image_files[0], self.frames[0].token)

    def __len__(self) -> int:
        return len(self.frames)

    def label_grid(self, index: int) -> torch.Tensor:
        labels = self.frames[index].load_labels()
        sem = torch.from_numpy(labels.semantics)
        return sem.masked_fill(~torch.from_numpy(labels.mask_camera), 255) if self.camera_mask else sem

    def __getitem__(self, index: int) -> dict[str, Any]:
        cur = self.frames[index]
        window = self._window(self.frames, index, lambda f: f.scene_name)
        native = np.stack([_frame_to_image(f, cur.ego2global) for f in window])
        images, l2i, flip = self._views([list(f.image_files) for f in window], native, self._rng(index), cur.token)
        labels = cur.load_labels()
        meta = {"token": cur.token, "scene": cur.scene_name, "index": index, "timestamp": cur.timestamp,
                "image_files": [str(p) for f in window for p in f.image_files], "occ_file": str(cur.label_file),
                "native_size": self.native_size, "image_size": self.image_size, "flipped": flip}
        if self.ray_origins:
            meta["ray_origins"] = occ3d_ray_origins(self.frames, index)
        item = {"images": torch.from_numpy(images), "lidar2img": torch.from_numpy(l2i),
                "occupancy": torch.from_numpy(labels.semantics), "meta": meta}
        if self.camera_mask:
            item["mask"] = torch.from_numpy(labels.mask_camera)
        return item


# --------------------------------------------------------------------------- the synthetic world
#: mmdet3d's annotation fields of a key frame without boxes (``nuscenes_converter._fill_trainval_infos``)
_NO_BOXES = {"gt_boxes": np.zeros((0, 7)), "gt_names": np.zeros(0, dtype="<U32"), "gt_velocity": np.zeros((0, 2)),
             "num_lidar_pts": np.zeros(0, dtype=np.int64), "num_radar_pts": np.zeros(0, dtype=np.int64),
             "valid_flag": np.zeros(0, dtype=bool)}


def _quat(m: np.ndarray) -> list[float]:
    return [float(x) for x in matrix_to_quat(m[:3, :3])]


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
    ego_grid = np.eye(4)  # Occ3D's grid frame is the ego frame
    gen = generation_range(OCC3D_PC_RANGE, OCC3D_VOXEL_SIZE, ego_grid)
    native = (int(synth.native_size[0]), int(synth.native_size[1]))
    rays = lidar_ray_directions()
    lidar2ego = synthetic_lidar2ego()
    scene_no = 0
    with tqdm(total=synth.num_train + synth.num_val, desc="occ3d scenes", unit="sample",
              disable=not show_progress) as bar:
        for split in ("train", "val"):
            infos = []
            for s, scene in split_scenes(synth, split, gen, OCC3D_VOXEL_SIZE, native):
                name, scene_no = f"scene-{scene_no:04d}", scene_no + 1
                grids = scene_labels_and_lidar_visibility(scene, ego_grid, OCC3D_PC_RANGE, OCC3D_VOXEL_SIZE, rays)
                for f, (sem, lidar_seen) in enumerate(grids):
                    token, ts = f"{scene.token}{f:03d}", frame_timestamp(synth.seed, s, f)
                    e2g = scene.ego2global(f)
                    cam_seen = camera_visibility(sem != OCC3D_FREE_LABEL, scene.rig, [c.cam2ego for c in scene.rig],
                                                 native, OCC3D_PC_RANGE, OCC3D_VOXEL_SIZE)
                    save_occ3d_labels(root / "gts" / name / token / LABEL_FILE, Occ3DLabels(sem, lidar_seen, cam_seen))
                    pose = {"ego2global_translation": e2g[:3, 3].tolist(), "ego2global_rotation": _quat(e2g)}
                    cams = {}
                    for c, rig in enumerate(scene.rig):
                        rel = f"samples/{rig.name}/{token}__{rig.name}__{ts}.png"
                        save_image(render_view(scene, f, c).rgb, root / rel)
                        c2l, c2g = np.linalg.inv(lidar2ego) @ rig.cam2ego, e2g @ rig.cam2ego
                        cams[rig.name] = {
                            "data_path": rel, "type": rig.name, "sample_data_token": f"{token}_{rig.name}",
                            "timestamp": ts, "cam_intrinsic": rig.intrinsic.copy(),
                            "sensor2ego_translation": rig.cam2ego[:3, 3].tolist(),
                            "sensor2ego_rotation": _quat(rig.cam2ego), **pose,
                            "sensor2lidar_rotation": c2l[:3, :3].copy(), "sensor2lidar_translation": c2l[:3, 3].copy(),
                            # SparseOcc stores this rotation for row vectors (p_global = p_cam @ R + t): transposed
                            "sensor2global_rotation": c2g[:3, :3].T.copy(),
                            "sensor2global_translation": c2g[:3, 3].copy()}
                    infos.append({
                        "token": token, "timestamp": ts, "scene_token": scene.token, "scene_name": name,
                        "lidar_path": f"samples/LIDAR_TOP/{token}__LIDAR_TOP__{ts}.pcd.bin", "sweeps": [],
                        "cams": cams, "lidar2ego_translation": lidar2ego[:3, 3].tolist(),
                        "lidar2ego_rotation": _quat(lidar2ego), **pose, **_NO_BOXES, "ann_infos": ([], []),
                        "occ_path": f"gts/{name}/{token}"})
                    bar.update(1)
            data = {"infos": infos, "metadata": {"version": "vg3s-synthetic"}}
            for names in (BEVDET_INFO_NAMES, SPARSEOCC_INFO_NAMES):
                save_pickle(data, root / names[split])
    link = root / SPARSEOCC_GTS_DIR
    if not link.is_symlink():
        link.symlink_to("gts", target_is_directory=True)
    write_manifest(root, "occ3d", synth,
                   {"info_files": BEVDET_INFO_NAMES, "sparseocc_info_files": SPARSEOCC_INFO_NAMES})
    return root
