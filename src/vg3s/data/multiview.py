"""The dataset item contract, the image pipeline every dataset shares, and the batch collation.

Every dataset plugin's datasets (:class:`MultiViewDataset` subclasses, or anything with the same attributes)
return items that are dicts::

    images     [T, S, 3, H, W] float32 in [0, 1]   (frame T - 1 is the current key frame)
    lidar2img  [T, S, 4, 4] float32                 (label-grid frame of the current frame -> pixels of each image)
    occupancy  [X, Y, Z] uint8 or None              (the dataset's LabelSpec ids; 255 = ignored)
    mask       [X, Y, Z] bool, optional             (voxels that count in loss and metrics, e.g. Occ3D's camera mask)
    meta       dict (token, scene, index, image files, label file, sizes, flipped; optional ray_origins [n, 3])

:func:`collate_batch` stacks items into a :class:`vg3s.interfaces.MultiViewBatch`. The formats' datasets are in
:mod:`vg3s.data.formats` (``<name>/reader.py``).

Random augmentation is seeded by ``(seed, epoch, index)`` so results do not depend on worker count or
order; call :meth:`MultiViewDataset.set_epoch` per epoch. A flip (``data.flip``) is drawn once per
sample and applies to every camera and frame, as the reference's ``rand_flip`` (one ``flip`` in
``_sample_augmentation`` for all images of a sample).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from vg3s.errors import DataError
from vg3s.interfaces import MultiViewBatch, VoxelGrid

from .files import load_image
from .labels import LabelSpec
from .transforms import flip_matrix, photometric_distortion, resize_crop_for

__all__ = ["MultiViewDataset", "collate_batch"]


class MultiViewDataset(Dataset):
    """Base of vg3s's datasets: the image pipeline (resize + crop, flip, photometric distortion) and the
    per-``(seed, epoch, index)`` augmentation draw every dataset shares.

    Args:
        root: dataset root.
        grid: label grid (its shape must match the label files).
        labels: the dataset's :class:`~vg3s.data.labels.LabelSpec`.
        image_size: ``(H, W)`` after resize / crop, or ``None`` for the native size.
        num_frames: ``T``, key frames per item (current one last; ``data.num_frames``).
        photometric / flip: random training augmentation (see :mod:`vg3s.data.transforms`).
        seed: augmentation seed.

    A subclass calls :meth:`_set_native_size` with its images' size, builds items with :meth:`_views` and
    implements :meth:`label_grid` (the labels alone, for the trivial baselines).
    """

    def __init__(self, root: str | os.PathLike, grid: VoxelGrid, labels: LabelSpec,
                 image_size: tuple[int, int] | None = None, num_frames: int = 1, photometric: bool = False,
                 flip: bool = False, seed: int = 0) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"dataset root {self.root} does not exist")
        if num_frames < 1:
            raise DataError(f"num_frames must be >= 1, got {num_frames}")
        self.grid, self.labels, self.num_frames = grid, labels, int(num_frames)
        self.photometric, self.flip, self.seed, self.epoch = photometric, flip, int(seed), 0
        self._image_size = None if image_size is None else tuple(int(v) for v in image_size)

    def _set_native_size(self, first_image: str | os.PathLike, sample: str) -> None:
        im = load_image(first_image, sample)
        self.native_size = (im.height, im.width)
        self.image_size = self._image_size or self.native_size
        self.resize_crop = resize_crop_for(self.native_size, self.image_size)

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draw (the same epoch gives the same augmentation)."""
        self.epoch = int(epoch)

    def label_grid(self, index: int) -> torch.Tensor:
        """``[X, Y, Z]`` labels of sample ``index`` with 255 outside its evaluation mask, read without the images."""
        raise NotImplementedError

    def _window(self, frames: list, index: int, scene_of) -> list:
        """The ``num_frames`` frames ending at ``frames[index]`` (sorted by scene, then time), oldest first; at the
        start of a scene its first frame is repeated, so the window never reaches into the previous scene."""
        window = []
        for t in range(self.num_frames):
            j = max(index - (self.num_frames - 1) + t, 0)
            while scene_of(frames[j]) != scene_of(frames[index]):
                j += 1
            window.append(frames[j])
        return window

    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, index])

    def _views(self, files: list[list[Path]], grid2img: np.ndarray, rng: np.random.Generator,
               sample: str) -> tuple[np.ndarray, np.ndarray, bool]:
        """``(images [T, S, 3, H, W] float32, lidar2img [T, S, 4, 4] float32, flipped)`` of ``files[t][s]`` whose
        native projections are ``grid2img [T, S, 4, 4]``; one flip draw for the whole sample."""
        t_n, s_n = len(files), len(files[0])
        flip = bool(self.flip) and bool(rng.random() < 0.5)
        ida = self.resize_crop.matrix
        if flip:
            ida = flip_matrix(self.image_size[1]) @ ida
        images = np.empty((t_n, s_n, 3, *self.image_size), dtype=np.float32)
        for t in range(t_n):
            for s in range(s_n):
                img = load_image(files[t][s], sample)
                if (img.height, img.width) != self.native_size:
                    raise DataError(f"sample {sample}: camera image {files[t][s]} is {img.height}x{img.width}, but "
                                    f"the dataset's images are {self.native_size[0]}x{self.native_size[1]}")
                arr = self.resize_crop.apply(img).astype(np.float32) / 255.0
                if flip:
                    arr = arr[:, ::-1]
                if self.photometric:
                    arr = photometric_distortion(arr, rng)
                images[t, s] = arr.transpose(2, 0, 1)
        return images, (ida @ np.asarray(grid2img, dtype=np.float64)).astype(np.float32), flip


def collate_batch(samples: list[dict[str, Any]]) -> MultiViewBatch:
    """Stack dataset items into a :class:`MultiViewBatch` (occupancy ``int64``, or ``None`` if any is missing; the
    evaluation masks, if every item has one)."""
    if not samples:
        raise DataError("collate_batch got an empty list of samples")
    sizes = {tuple(s["images"].shape) for s in samples}
    if len(sizes) > 1:
        raise DataError(f"collate_batch: samples have different image tensor shapes {sorted(sizes)}; "
                        "set data.image_size so every sample is resized to the same size")
    occ = [s["occupancy"] for s in samples]
    occupancy = None if any(o is None for o in occ) else torch.stack([torch.as_tensor(o) for o in occ]).long()
    masks = [s.get("mask") for s in samples]
    mask = None if any(m is None for m in masks) else torch.stack([torch.as_tensor(m, dtype=torch.bool) for m in masks])
    return MultiViewBatch(images=torch.stack([s["images"] for s in samples]),
                          lidar2img=torch.stack([s["lidar2img"] for s in samples]),
                          occupancy=occupancy, mask=mask, meta=[s["meta"] for s in samples])
