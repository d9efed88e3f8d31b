"""The SSCBench-KITTI-360 format's dataset: the front-left camera (``S = 1``) and the voxel labels of a split's
sequences."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import Dataset

from vg3s.data.multiview import MultiViewDataset
from vg3s.data.roots import dataset_root, voxel_grid
from vg3s.errors import DataError
from vg3s.interfaces import VoxelGrid

from .calib import Kitti360Calib, load_kitti360_calib, read_poses
from .labels import (
    FRAME_STRIDE,
    KITTI360_LABELS,
    KITTI360_PC_RANGE,
    KITTI360_SHAPE,
    KITTI360_VOXEL_SIZE,
    SSCBENCH_SPLITS,
    load_preprocessed_labels,
    read_sscbench_voxels,
    sequence_name,
)

if TYPE_CHECKING:
    from vg3s.data.formats import ShowOptions

    from .config import Kitti360DataConfig

log = logging.getLogger("vg3s.data.kitti360")  # the name logging configurations know it by

__all__ = ["Kitti360Frame", "split_sequences", "sscbench_frames", "Kitti360Dataset", "build_kitti360", "open_split"]


@dataclass(frozen=True)
class Kitti360Frame:
    """One SSCBench sample (one camera, ``S = 1``).

    Attributes:
        lidar2img: ``[1, 4, 4]`` label (Velodyne) frame -> pixels of the front-left image.
        pose: ``[4, 4]`` IMU -> world of the frame, if a pose file lists it.
        velo2world: ``[4, 4]`` Velodyne -> world (``pose @ cam_to_pose @ inv(cam_to_velo)``, the devkit's chain),
            if the pose and ``calib_cam_to_pose.txt`` are there; relates the frames of a sequence (temporal input:
            ``lidar2img_prev = lidar2img @ inv(velo2world_prev) @ velo2world``).
        segment: the run of the sequence the frame is in: a new run starts after a gap in SSCBench's 5-frame
            sampling (frames missing, as between the synthetic writer's scenes); temporal windows stay in a run.
    """

    sequence: str
    frame: int
    image_file: Path
    label_file: Path
    invalid_file: Path
    preprocessed_file: Path
    lidar2img: np.ndarray
    pose: np.ndarray | None
    velo2world: np.ndarray | None
    segment: int = 0

    @property
    def token(self) -> str:
        return f"{self.sequence}/{self.frame:06d}"

    def load_labels(self) -> np.ndarray:
        """``[256, 256, 32]`` uint8 training labels: from ``voxels/`` if present, else the preprocessed ``.npy``."""
        if self.label_file.is_file() or not self.preprocessed_file.is_file():
            return read_sscbench_voxels(self.label_file, self.invalid_file, self.token)
        return load_preprocessed_labels(self.preprocessed_file, self.token)


def split_sequences(root: str | os.PathLike, split: str) -> list[str]:
    """The sequences of ``split``: from ``manifest.json`` (written by :func:`~.writer.write_kitti360_synthetic`) if the
    root has one, else SSCBench's :data:`SSCBENCH_SPLITS`."""
    man = Path(root) / "manifest.json"
    if man.is_file():
        splits = json.loads(man.read_text()).get("splits", {})
        if split in splits:
            return list(splits[split])
    if split not in SSCBENCH_SPLITS:
        raise DataError(f"unknown SSCBench split {split!r}; use one of {sorted(SSCBENCH_SPLITS)}")
    return [sequence_name(n) for n in SSCBENCH_SPLITS[split]]


def _pose_file(seq_dir: Path, root: Path, seq: str) -> Path | None:
    for p in (seq_dir / "pose.txt", seq_dir / "poses.txt", root / "data_poses" / seq / "poses.txt"):
        if p.is_file():
            return p
    return None



def sscbench_frames(root: str | os.PathLike, sequences: Sequence[str], calib: Kitti360Calib | None = None,
                    preprocess_dir: str = "preprocess") -> list[Kitti360Frame]:
    """The samples of ``sequences``, sorted by sequence and frame: every frame with a ``voxels/*.label`` (or, for
    a root with only the preprocessed labels, a ``<preprocess_dir>/labels/<seq>/*_1_1.npy``). ``calib``: default
    :func:`load_kitti360_calib` of ``root`` (the benchmark's convention)."""
    root = Path(root)
    calib = load_kitti360_calib(root) if calib is None else calib
    frames = []
    for seq in sequences:
        seq_dir = root / "data_2d_raw" / seq
        pre_dir = root / preprocess_dir / "labels" / seq
        ids = {int(p.stem) for p in (seq_dir / "voxels").glob("*.label") if p.stem.isdigit()}
        ids |= {int(p.name[:-len("_1_1.npy")]) for p in pre_dir.glob("*_1_1.npy") if p.name[:-8].isdigit()}
        if not ids:
            raise DataError(f"SSCBench sequence {seq} has no samples: no {seq_dir / 'voxels'}/*.label and no "
                            f"{pre_dir}/*_1_1.npy under the root {root}")
        pf = _pose_file(seq_dir, root, seq)
        poses = read_poses(pf) if pf is not None else {}
        img_dir = seq_dir / "image_00" / "data_rect"
        segment, prev = 0, None
        for i in sorted(ids):
            if prev is not None and i - prev > FRAME_STRIDE:
                segment += 1
            prev = i
            image = img_dir / f"{i:06d}.png"  # SSCBench's names; raw KITTI-360 uses 10 digits
            if not image.is_file() and (img_dir / f"{i:010d}.png").is_file():
                image = img_dir / f"{i:010d}.png"
            pose = poses.get(i)
            velo2world = None
            if pose is not None and calib.cam_to_pose is not None:
                velo2world = pose @ calib.cam_to_pose @ np.linalg.inv(calib.cam_to_velo)
            frames.append(Kitti360Frame(seq, i, image, seq_dir / "voxels" / f"{i:06d}.label",
                                        seq_dir / "voxels" / f"{i:06d}.invalid", pre_dir / f"{i:06d}_1_1.npy",
                                        calib.lidar2img[None].copy(), pose, velo2world, segment))
    return frames


class Kitti360Dataset(MultiViewDataset):
    """SSCBench-KITTI-360 samples: the front-left image (``S = 1``) and the voxel labels, in vg3s's label ids
    (:data:`KITTI360_LABELS`: SSCBench's training labels remapped so empty is last; 255 stays ignored).

    ``lidar2img`` maps the Velodyne (label) frame to pixels (:attr:`Kitti360Calib.lidar2img`); with
    ``num_frames > 1`` the earlier samples of the sequence are projected through the poses
    (``lidar2img @ inv(velo2world_prev) @ velo2world``), which needs the pose files and ``calib_cam_to_pose.txt``.

    Args:
        root: the KITTI-360 root; sequences: the sequences of the split (:func:`split_sequences`).
        preprocess_dir, apply_r_rect: see :class:`~.config.Kitti360DataConfig`.
        grid, image_size, num_frames, photometric, flip, seed: see :class:`~vg3s.data.multiview.MultiViewDataset`.
    """

    def __init__(self, root: str | os.PathLike, sequences: Sequence[str], grid, image_size=None, num_frames: int = 1,
                 photometric: bool = False, flip: bool = False, seed: int = 0, preprocess_dir: str = "preprocess",
                 apply_r_rect: bool = False) -> None:
        super().__init__(root, grid, KITTI360_LABELS, image_size, num_frames, photometric, flip, seed)
        if tuple(grid.shape) != KITTI360_SHAPE:
            raise DataError(f"data.grid gives {list(grid.shape)} voxels, but SSCBench-KITTI-360 labels are "
                            f"{list(KITTI360_SHAPE)} over {list(KITTI360_PC_RANGE)} m; keep data.grid's default")
        self.calib = load_kitti360_calib(self.root, apply_r_rect)
        log.info("KITTI-360 calibration: %s", self.calib.source)
        self.frames = sscbench_frames(self.root, sequences, self.calib, preprocess_dir=preprocess_dir)
        if self.num_frames > 1 and any(f.velo2world is None for f in self.frames):
            raise DataError(f"data.num_frames={self.num_frames} needs every sample's pose (pose.txt / poses.txt) and "
                            f"{self.root / 'calibration' / 'calib_cam_to_pose.txt'}; use num_frames=1 without them")
        self._lut = KITTI360_LABELS.file_lut()
        self._set_native_size(self.frames[0].image_file, self.frames[0].token)

    def __len__(self) -> int:
        return len(self.frames)

    def label_grid(self, index: int) -> torch.Tensor:
        return torch.from_numpy(self._lut[self.frames[index].load_labels()])

    def __getitem__(self, index: int) -> dict[str, Any]:
        cur = self.frames[index]
        window = self._window(self.frames, index, lambda f: (f.sequence, f.segment))
        native = np.stack([f.lidar2img if f is cur else f.lidar2img @ np.linalg.inv(f.velo2world) @ cur.velo2world
                           for f in window])
        images, l2i, flip = self._views([[f.image_file] for f in window], native, self._rng(index), cur.token)
        labels = self.label_grid(index)
        meta = {"token": cur.token, "scene": cur.sequence, "index": index, "frame": cur.frame,
                "image_files": [str(f.image_file) for f in window], "occ_file": str(cur.label_file),
                "native_size": self.native_size, "image_size": self.image_size, "flipped": flip}
        return {"images": torch.from_numpy(images), "lidar2img": torch.from_numpy(l2i),
                "occupancy": labels, "meta": meta}


def build_kitti360(cfg: Kitti360DataConfig, image_size: tuple[int, int], seed: int = 0) -> tuple[Dataset, Dataset]:
    """``data=kitti360_sscbench``: the front-left camera + SSCBench voxels (:class:`Kitti360Dataset`)."""
    root, grid = dataset_root(cfg), voxel_grid(cfg)
    common = dict(root=root, grid=grid, image_size=tuple(image_size), num_frames=cfg.num_frames, seed=seed,
                  preprocess_dir=cfg.preprocess_dir, apply_r_rect=cfg.apply_r_rect)
    try:
        train_seqs, val_seqs = split_sequences(root, cfg.train_split), split_sequences(root, cfg.val_split)
    except DataError as e:
        raise DataError(f"data.train_split / data.val_split: {e}") from None
    train = Kitti360Dataset(sequences=train_seqs, photometric=cfg.photometric, flip=cfg.flip, **common)
    val = Kitti360Dataset(sequences=val_seqs, **common)
    return train, val


def open_split(root: Path, split: str, options: ShowOptions) -> Kitti360Dataset:
    """Split ``split`` of an SSCBench-KITTI-360 root, for ``data show``."""
    return Kitti360Dataset(root, split_sequences(root, split), VoxelGrid(KITTI360_PC_RANGE, KITTI360_VOXEL_SIZE))
