"""The nuScenes format's dataset: surround-view images and SurroundOcc labels through a GaussianFormer-format
info file (:mod:`.infos`), for ``data=nuscenes`` and ``data=synthetic``.

Frames (``data.num_frames = T``): the ``T - 1`` previous key frames of the same scene feed temporal
VFMs, oldest first, each camera's ``lidar2img`` taken from the *current* frame's LiDAR to that
earlier image (``inv(ego2global_cam(t) @ cam2ego @ inv(K)) @ ego2global_lidar(now) @ lidar2ego``: both
frames' ego poses). At the start of a scene the earliest available key frame is repeated
(``[f0, f0, f1]`` for frame 1 and ``T = 3``), so the sequence stays in time order; BEVDet4D's
``get_adj_info`` substitutes the current frame instead, which would put it before its own past.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from vg3s.data.configs import GridConfig
from vg3s.data.files import load_labels, load_pickle
from vg3s.data.formats import ShowOptions
from vg3s.data.geometry import CAMERA_NAMES, lidar2img_from_info, sensor_to_global
from vg3s.data.labels import LabelSpec
from vg3s.data.multiview import MultiViewDataset
from vg3s.data.roots import dataset_root, voxel_grid
from vg3s.errors import DataError
from vg3s.interfaces import VoxelGrid

from .infos import INFO_NAMES, OCC_DIR, occ_path_of, validate_infos
from .labels import SURROUNDOCC_LABELS

__all__ = ["OccupancyDataset", "build_nuscenes", "open_split"]


class OccupancyDataset(MultiViewDataset):
    """Surround-view images with SurroundOcc occupancy labels through a GaussianFormer-format info file.

    Args:
        root: dataset root; image file names in the info file are relative to it.
        info_file: info pickle (absolute, or relative to ``root``).
        occ_dir: SurroundOcc label directory relative to ``root``; ``None`` loads no labels.
        labels: the label set (default: nuScenes-SurroundOcc's, :data:`~.labels.SURROUNDOCC_LABELS`).
        grid, image_size, num_frames, photometric, flip, seed: see :class:`MultiViewDataset`.
    """

    def __init__(self, root: str | os.PathLike, info_file: str | os.PathLike, occ_dir: str | None,
                 grid: VoxelGrid, labels: LabelSpec | None = None, image_size: tuple[int, int] | None = None,
                 num_frames: int = 1, photometric: bool = False, flip: bool = False, seed: int = 0) -> None:
        labels = SURROUNDOCC_LABELS if labels is None else labels
        super().__init__(root, grid, labels, image_size, num_frames, photometric, flip, seed)
        info_path = Path(info_file) if Path(info_file).is_absolute() else self.root / info_file
        self.info_path = info_path
        self.infos, metadata = validate_infos(load_pickle(info_path), info_path)
        # the reference sorts key frames by scene token, then index
        self.keyframes = sorted(metadata, key=lambda m: (m[0], m[1]))
        if not self.keyframes:
            raise DataError(f"info file {info_path} lists no key frames")
        self.occ_dir = occ_dir
        first = self.infos[self.keyframes[0][0]][self.keyframes[0][1]]
        self._set_native_size(self.root / first["data"][CAMERA_NAMES[0]]["filename"], first["token"])

    def __len__(self) -> int:
        return len(self.keyframes)

    def label_grid(self, index: int) -> torch.Tensor:
        frame = self.frame(index)
        return torch.from_numpy(load_labels(occ_path_of(frame, self.root, self.occ_dir), self.grid.shape,
                                            frame["token"], empty_label=self.labels.empty_label))

    def frame(self, index: int) -> dict[str, Any]:
        """The info record of key frame ``index``."""
        scene, idx = self.keyframes[index]
        return self.infos[scene][idx]

    def __getitem__(self, index: int) -> dict[str, Any]:
        scene, idx = self.keyframes[index]
        frames = self.infos[scene]
        current = frames[idx]
        token = current["token"]
        lidar = current["data"]["LIDAR_TOP"]
        window = [frames[max(idx - (self.num_frames - 1) + t, 0)] for t in range(self.num_frames)]
        files = [[self.root / f["data"][cam]["filename"] for cam in CAMERA_NAMES] for f in window]
        native = np.stack([np.stack([lidar2img_from_info(f["data"][cam], lidar) for cam in CAMERA_NAMES])
                           for f in window])
        images, l2i, flip = self._views(files, native, self._rng(index), token)
        occ, occ_file = None, None
        if self.occ_dir is not None:
            occ_file = occ_path_of(current, self.root, self.occ_dir)
            occ = torch.from_numpy(load_labels(occ_file, self.grid.shape, token, empty_label=self.labels.empty_label))
        meta = {"token": token, "scene": scene, "index": int(idx), "timestamp": current.get("timestamp"),
                "image_files": [str(p) for row in files for p in row],
                "occ_file": None if occ_file is None else str(occ_file),
                "native_size": self.native_size, "image_size": self.image_size, "flipped": flip,
                "lidar2global": sensor_to_global(lidar)}
        return {"images": torch.from_numpy(images), "lidar2img": torch.from_numpy(l2i), "occupancy": occ,
                "meta": meta}



def build_nuscenes(cfg: Any, image_size: tuple[int, int], seed: int = 0) -> tuple[Dataset, Dataset]:
    """``data=nuscenes`` and ``data=synthetic`` (a :class:`~.config.NuScenesDataConfig`): GaussianFormer info files
    + SurroundOcc labels (:class:`OccupancyDataset`)."""
    root, grid = dataset_root(cfg), voxel_grid(cfg)
    names = (cfg.train_info, cfg.val_info, cfg.occ_dir)
    if cfg.generates_missing_root:  # the generator always writes the nuScenes / SurroundOcc default names
        names = (INFO_NAMES["train"], INFO_NAMES["val"], OCC_DIR)
    common = dict(root=root, occ_dir=names[2], grid=grid, image_size=tuple(image_size), num_frames=cfg.num_frames,
                  seed=seed, labels=cfg.label_spec())
    train = OccupancyDataset(info_file=names[0], photometric=cfg.photometric, flip=cfg.flip, **common)
    val = OccupancyDataset(info_file=names[1], **common)
    return train, val


def _grid_from_manifest(root: Path, pc_range: tuple[float, ...] | None, voxel_size: float | None) -> VoxelGrid:
    """The grid given, else the one ``manifest.json`` records (a generated root), else :class:`GridConfig`'s."""
    man = root / "manifest.json"
    if (pc_range is None or voxel_size is None) and man.is_file():
        split = json.loads(man.read_text())["splits"][0]
        pc_range = pc_range or split["pc_range"]
        voxel_size = voxel_size or split["voxel_size"]
    return VoxelGrid(tuple(pc_range or GridConfig().pc_range), float(voxel_size or GridConfig().voxel_size))


def open_split(root: Path, split: str, options: ShowOptions) -> OccupancyDataset:
    """Split ``split`` of a nuScenes-layout root, for ``data show``."""
    grid = _grid_from_manifest(root, options.pc_range, options.voxel_size)
    return OccupancyDataset(root, options.info or INFO_NAMES[split], options.occ_dir, grid, SURROUNDOCC_LABELS)
