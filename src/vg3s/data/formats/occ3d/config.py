"""The Occ3D-nuScenes format's dataset plugin (torch-free): ``occ3d_nuscenes``, and its :data:`FORMAT`."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from vg3s.data.configs import DataConfig, GridConfig, conformance_synthetic
from vg3s.data.formats import DatasetFormat

if TYPE_CHECKING:
    from vg3s.data.labels import LabelSpec

__all__ = ["Occ3DDataConfig", "FORMAT"]


@dataclass
class Occ3DDataConfig(DataConfig):
    """``data=occ3d_nuscenes``: nuScenes cameras + Occ3D-nuScenes labels (docs/datasets.md).

    ``root`` holds ``samples/CAM_*/``, ``gts/<scene>/<token>/labels.npz`` and BEVDet-style info pickles (``occ_path``
    per sample; ``python -m vg3s data infos --format occ3d`` writes them from a nuScenes root). Labels: 0 others ..
    16 vegetation, 17 free, on 200 x 200 x 16 voxels of 0.4 m over [-40, -40, -1, 40, 40, 5.4] m in the ego frame.
    mIoU is over the 17 non-free classes inside ``mask_camera`` (the standard protocol); RayIoU (SparseOcc, at 1 / 2 /
    4 m) is reported beside it.

    Attributes:
        train_info / val_info: BEVDet info pickles, relative to ``root``.
        gts_dir: read labels from ``<root>/<gts_dir>/<scene_name>/<token>/labels.npz`` (SparseOcc) instead of the
            info files' ``occ_path`` / ``occ_gt_path``; ``None``: the info files' paths.
        train_camera_mask: train only on ``mask_camera`` voxels (BEVDet / FlashOcc ``use_mask=True``, the common
            setting); ``false`` trains on every voxel. Evaluation always uses the mask.
        rayiou: compute RayIoU in evaluation (it casts ~30k rays per origin: seconds per sample on a CPU).
    """

    _target_: str = "vg3s.data.builder.build_occ3d"
    name: str = "occ3d_nuscenes"
    root: str | None = "data/occ3d-nuscenes"
    train_info: str = "bevdetv2-nuscenes_infos_train.pkl"
    val_info: str = "bevdetv2-nuscenes_infos_val.pkl"
    gts_dir: str | None = None
    train_camera_mask: bool = True
    rayiou: bool = True
    grid: GridConfig = field(default_factory=lambda: GridConfig([-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], 0.4))
    num_workers: int = 4
    presets: ClassVar[dict[str, dict[str, Any]]] = {"demo": {"image_size": [112, 224], "num_workers": 0}}
    layout: ClassVar[str] = ("the Occ3D-nuScenes directory holding samples/CAM_*/, gts/<scene>/<token>/labels.npz and "
                             "the BEVDet info files {self.train_info} / {self.val_info} (docs/datasets.md)")

    def label_spec(self) -> LabelSpec:
        from .labels import OCC3D_LABELS

        return OCC3D_LABELS

    @property
    def native_size(self) -> tuple[int, int]:
        from vg3s.data.formats.nuscenes.labels import NUSCENES_NATIVE_SIZE

        return NUSCENES_NATIVE_SIZE

    @classmethod
    def conformance_config(cls, tmp_dir: str | os.PathLike) -> Occ3DDataConfig:
        from .writer import write_occ3d_synthetic

        root = write_occ3d_synthetic(os.path.join(tmp_dir, "occ3d"), conformance_synthetic(native_size=[24, 40]), False)
        return cls(root=str(root), image_size=[24, 40], num_workers=0)


FORMAT = DatasetFormat(
    name="occ3d",
    summary="Occ3D-nuScenes (200 x 200 x 16 ego grid, camera masks; data=occ3d_nuscenes)",
    writer="vg3s.data.formats.occ3d.writer:write_occ3d_synthetic",
    reader="vg3s.data.formats.occ3d.reader:open_split",
    infos="occ3d",
    info_builder="vg3s.data.formats.nuscenes.devkit:build_nuscenes_infos",
    rank=1,
)
