"""Build the train / val datasets of a dataset plugin's config (or the Hydra ``data`` node).

:func:`build_datasets` calls the config's builder (``_target_``) as ``builder(cfg, image_size=..., seed=...)``.
The built-in datasets' builders are their formats' (``vg3s.data.formats.<format>.reader``), re-exported here
because their configs' ``_target_`` names them so. Every dataset they return has ``labels`` (its
:class:`~vg3s.data.labels.LabelSpec`), ``num_frames``, ``set_epoch`` and items as :mod:`vg3s.data.multiview`
describes.
"""

from __future__ import annotations

from typing import Any

from torch.utils.data import Dataset

from vg3s.errors import ContractError

from .configs import DataConfig, to_data_config
from .formats.kitti360.reader import build_kitti360
from .formats.nuscenes.reader import build_nuscenes
from .formats.occ3d.reader import build_occ3d
from .roots import dataset_root, native_image_size, voxel_grid

__all__ = ["build_datasets", "voxel_grid", "native_image_size", "dataset_root", "build_nuscenes", "build_occ3d",
           "build_kitti360"]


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
