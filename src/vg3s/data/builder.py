"""Build the train / val datasets of a dataset plugin's config (or the Hydra ``data`` node).

:func:`build_datasets` calls the config's builder (``_target_``) as ``builder(cfg, image_size=..., seed=...)``;
vg3s's own builders are below, one per built-in dataset plugin. Every dataset they return has ``labels`` (its
:class:`~vg3s.data.labels.LabelSpec`), ``num_frames``, ``set_epoch`` and items as :mod:`vg3s.data.dataset`
describes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from vg3s.errors import ContractError, DataError
from vg3s.interfaces import VoxelGrid

from .configs import DataConfig, to_data_config
from .datasets import Kitti360DataConfig, NuScenesDataConfig, Occ3DDataConfig

__all__ = ["build_datasets", "voxel_grid", "native_image_size", "dataset_root", "build_nuscenes", "build_occ3d",
           "build_kitti360"]


def voxel_grid(cfg: DataConfig | Any) -> VoxelGrid:
    """The label :class:`VoxelGrid` of a data config."""
    g = to_data_config(cfg).grid
    return VoxelGrid(tuple(float(x) for x in g.pc_range), float(g.voxel_size))


def native_image_size(cfg: DataConfig | Any) -> tuple[int, int]:
    """``(H, W)`` of the images on disk, for ``VFM.preferred_image_size`` when ``data.image_size`` is null."""
    return to_data_config(cfg).native_size


def dataset_root(cfg: DataConfig | Any, show_progress: bool = True) -> Path:
    """The dataset root: the (generated on first use) synthetic cache, or the checked root of another dataset."""
    cfg = to_data_config(cfg)
    if cfg.name == "synthetic":
        from .synthetic import ensure_synthetic

        return ensure_synthetic(cfg, show_progress)
    return Path(cfg.require_root())


def build_datasets(cfg: DataConfig | Any, image_size: tuple[int, int], seed: int = 0) -> tuple[Dataset, Dataset]:
    """``(train, val)`` datasets of ``cfg``'s plugin; train has photometric distortion / flip if enabled.

    ``image_size`` is the ``(H, W)`` every image is resized + cropped to (``data.image_size``, or
    ``VFM.preferred_image_size(native_image_size(cfg))`` when that is null); each sample holds
    ``data.num_frames`` key frames.
    """
    from vg3s.registry.hydra import import_path

    cfg = to_data_config(cfg)
    try:
        builder = import_path(cfg._target_)
    except (ImportError, AttributeError, ValueError) as e:
        raise ContractError(f"data={cfg.name}: its builder {cfg._target_!r} cannot be imported: {e}") from e
    out = builder(cfg, image_size=tuple(image_size), seed=int(seed))
    if not (isinstance(out, tuple) and len(out) == 2):
        raise ContractError(f"data={cfg.name}: builder {cfg._target_} must return (train, val) datasets, got "
                            f"{type(out).__name__}")
    return out


def build_nuscenes(cfg: NuScenesDataConfig, image_size: tuple[int, int], seed: int = 0) -> tuple[Dataset, Dataset]:
    """``data=nuscenes`` and ``data=synthetic``: GaussianFormer info files + SurroundOcc labels
    (:class:`~vg3s.data.dataset.OccupancyDataset`)."""
    from .dataset import OccupancyDataset
    from .infos import INFO_NAMES, OCC_DIR

    root, grid = dataset_root(cfg), voxel_grid(cfg)
    names = (cfg.train_info, cfg.val_info, cfg.occ_dir)
    if cfg.name == "synthetic":  # the generator always writes the nuScenes / SurroundOcc default names
        names = (INFO_NAMES["train"], INFO_NAMES["val"], OCC_DIR)
    common = dict(root=root, occ_dir=names[2], grid=grid, image_size=tuple(image_size), num_frames=cfg.num_frames,
                  seed=seed, labels=cfg.label_spec())
    train = OccupancyDataset(info_file=names[0], photometric=cfg.photometric, flip=cfg.flip, **common)
    val = OccupancyDataset(info_file=names[1], **common)
    return train, val


def build_occ3d(cfg: Occ3DDataConfig, image_size: tuple[int, int], seed: int = 0) -> tuple[Dataset, Dataset]:
    """``data=occ3d_nuscenes``: BEVDet info files + Occ3D labels (:class:`~vg3s.data.occ3d.Occ3DDataset`); the val
    split carries the camera mask (and RayIoU origins when ``data.rayiou``), the train split the mask when
    ``data.train_camera_mask``."""
    from .occ3d import Occ3DDataset

    root, grid = dataset_root(cfg), voxel_grid(cfg)
    common = dict(root=root, grid=grid, image_size=tuple(image_size), num_frames=cfg.num_frames, seed=seed,
                  gts_dir=cfg.gts_dir)
    train = Occ3DDataset(info_file=cfg.train_info, photometric=cfg.photometric, flip=cfg.flip,
                         camera_mask=cfg.train_camera_mask, **common)
    val = Occ3DDataset(info_file=cfg.val_info, camera_mask=True, ray_origins=cfg.rayiou, **common)
    return train, val


def build_kitti360(cfg: Kitti360DataConfig, image_size: tuple[int, int], seed: int = 0) -> tuple[Dataset, Dataset]:
    """``data=kitti360_sscbench``: the front-left camera + SSCBench voxels (:class:`~vg3s.data.kitti360.
    Kitti360Dataset`)."""
    from .kitti360 import Kitti360Dataset, split_sequences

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
