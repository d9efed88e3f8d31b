"""The Occ3D-nuScenes format's dataset: six cameras, ``labels.npz``, the camera mask and the RayIoU origins."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import Dataset

from vg3s.data.multiview import MultiViewDataset
from vg3s.data.rays import scene_ray_origins
from vg3s.data.roots import dataset_root, voxel_grid
from vg3s.errors import DataError
from vg3s.interfaces import VoxelGrid

from .infos import BEVDET_INFO_NAMES, Occ3DFrame, load_bevdet_infos, occ3d_frames
from .labels import OCC3D_LABELS, OCC3D_PC_RANGE, OCC3D_SHAPE, OCC3D_VOXEL_SIZE

if TYPE_CHECKING:
    from vg3s.data.formats import ShowOptions

    from .config import Occ3DDataConfig

__all__ = ["Occ3DDataset", "occ3d_ray_origins", "build_occ3d", "open_split"]


def occ3d_ray_origins(frames: Sequence[Occ3DFrame], index: int) -> np.ndarray:
    """RayIoU origins ``[T, 3]`` of ``frames[index]``: the LiDAR positions of its scene's key frames in its ego
    frame, as SparseOcc's ``EgoPoseDataset`` (:func:`vg3s.data.rays.scene_ray_origins`)."""
    scene = [f for f in frames if f.scene_name == frames[index].scene_name]
    ref = next(i for i, f in enumerate(scene) if f is frames[index])
    return scene_ray_origins(np.stack([f.ego2global for f in scene]), np.stack([f.lidar2ego for f in scene]), ref)


def _frame_to_image(frame: Occ3DFrame, ego2global_now: np.ndarray) -> np.ndarray:
    """``[6, 4, 4]``: the label (ego) frame of the key frame with pose ``ego2global_now`` -> pixels of ``frame``'s
    images (``ego2img @ inv(ego2global) @ ego2global_now``)."""
    return frame.ego2img @ np.linalg.inv(frame.ego2global) @ ego2global_now


class Occ3DDataset(MultiViewDataset):
    """Occ3D-nuScenes samples: the six cameras (``num_frames`` key frames) and ``labels.npz``.

    Items follow :mod:`vg3s.data.multiview`: ``lidar2img`` maps the key frame's ego frame (the label grid's) to
    pixels, ``occupancy`` is ``semantics``, ``mask`` is ``mask_camera`` when ``camera_mask`` is set, and
    ``meta["ray_origins"]`` holds the RayIoU origins (:func:`occ3d_ray_origins`) when ``ray_origins`` is set.
    Earlier frames of a scene are projected with both ego poses, as
    :class:`~vg3s.data.formats.nuscenes.reader.OccupancyDataset` does; the first key frame of a scene is repeated
    at its start.

    Args:
        root: the dataset root; info_file: a BEVDet info pickle (relative to ``root`` or absolute).
        gts_dir: see :class:`~.config.Occ3DDataConfig`.
        camera_mask / ray_origins: see above.
        grid, image_size, num_frames, photometric, flip, seed: see :class:`~vg3s.data.multiview.MultiViewDataset`.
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


def build_occ3d(cfg: Occ3DDataConfig, image_size: tuple[int, int], seed: int = 0) -> tuple[Dataset, Dataset]:
    """``data=occ3d_nuscenes``: BEVDet info files + Occ3D labels (:class:`Occ3DDataset`); the val
    split carries the camera mask (and RayIoU origins when ``data.rayiou``), the train split the mask when
    ``data.train_camera_mask``."""
    root, grid = dataset_root(cfg), voxel_grid(cfg)
    common = dict(root=root, grid=grid, image_size=tuple(image_size), num_frames=cfg.num_frames, seed=seed,
                  gts_dir=cfg.gts_dir)
    train = Occ3DDataset(info_file=cfg.train_info, photometric=cfg.photometric, flip=cfg.flip,
                         camera_mask=cfg.train_camera_mask, **common)
    val = Occ3DDataset(info_file=cfg.val_info, camera_mask=True, ray_origins=cfg.rayiou, **common)
    return train, val


def open_split(root: Path, split: str, options: ShowOptions) -> Occ3DDataset:
    """Split ``split`` of an Occ3D-nuScenes root, for ``data show``."""
    return Occ3DDataset(root, options.info or BEVDET_INFO_NAMES[split], VoxelGrid(OCC3D_PC_RANGE, OCC3D_VOXEL_SIZE))
