"""The nuScenes format's dataset plugins (torch-free): ``nuscenes`` and ``synthetic``, and its :data:`FORMAT`."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from vg3s.data.configs import DataConfig, GridConfig, SurroundOccGridConfig, SyntheticConfig, conformance_synthetic
from vg3s.data.formats import DatasetFormat

if TYPE_CHECKING:
    from vg3s.data.labels import LabelSpec

__all__ = ["NuScenesDataConfig", "SyntheticDataConfig", "FORMAT", "DEMO_IMAGES"]

#: the demo preset's image size (all built-in datasets)
DEMO_IMAGES: dict[str, dict[str, Any]] = {"demo": {"image_size": [112, 224]}}


@dataclass
class NuScenesDataConfig(DataConfig):
    """``data=nuscenes``: nuScenes cameras + SurroundOcc dense occupancy labels (the paper's setting).

    Build the info files with ``python -m vg3s data infos --root <nuscenes>`` (``pip install vg3s[nuscenes]``);
    see docs/data.md. ``image_size=None``: the VFM's preferred size of 900 x 1600 (294 x 518 for VGGT).

    Attributes:
        train_info / val_info: GaussianFormer / SelfOcc-format info pickles, relative to ``root``.
        occ_dir: SurroundOcc label directory, relative to ``root`` (``<occ_dir>/<LIDAR_TOP basename>.npy``).
    """

    _target_: str = "vg3s.data.builder.build_nuscenes"
    name: str = "nuscenes"
    root: str | None = "data/nuscenes"
    train_info: str = "nuscenes_infos_train_sweeps_occ.pkl"
    val_info: str = "nuscenes_infos_val_sweeps_occ.pkl"
    occ_dir: str = "surroundocc/samples"
    grid: SurroundOccGridConfig = field(default_factory=SurroundOccGridConfig)
    num_workers: int = 4
    presets: ClassVar[dict[str, dict[str, Any]]] = DEMO_IMAGES
    layout: ClassVar[str] = ("the nuScenes directory holding samples/CAM_*/ images, the info files {self.train_info} / "
                             "{self.val_info} (`python -m vg3s data infos --root ...`) and the SurroundOcc labels in "
                             "{self.occ_dir}/ (docs/data.md)")

    def label_spec(self) -> LabelSpec:
        from .labels import SURROUNDOCC_LABELS

        return SURROUNDOCC_LABELS

    @property
    def native_size(self) -> tuple[int, int]:
        from .labels import NUSCENES_NATIVE_SIZE

        return NUSCENES_NATIVE_SIZE

    @classmethod
    def conformance_config(cls, tmp_dir: str | os.PathLike) -> NuScenesDataConfig:
        from .writer import generate_dataset

        root = os.path.join(tmp_dir, "nuscenes")
        grid = _small_grid()
        generate_dataset(root, conformance_synthetic(), grid, show_progress=False)
        return cls(root=root, grid=grid, image_size=[40, 64], num_workers=0)


def _small_grid() -> SurroundOccGridConfig:
    return SurroundOccGridConfig(pc_range=[-20.0, -20.0, -4.0, 20.0, 20.0, 4.0], voxel_size=1.0)


@dataclass
class SyntheticDataConfig(NuScenesDataConfig):
    """``data=synthetic``: the built-in procedurally generated scenes, in the nuScenes + SurroundOcc file layout.

    Generated on first use into ``synthetic.cache_dir/<hash of the generation parameters>``, reused afterwards,
    regenerated when a generation parameter changes; ``root`` set: that directory (made by
    ``python -m vg3s data generate``). The demo preset: 112 x 224 images and the near-field grid.

    Attributes:
        synthetic: the generator's settings.
    """

    _target_: str = "vg3s.data.builder.build_nuscenes"
    name: str = "synthetic"
    root: str | None = None
    num_workers: int = 0
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    presets: ClassVar[dict[str, dict[str, Any]]] = DEMO_IMAGES
    generates_missing_root: ClassVar[bool] = True

    @property
    def native_size(self) -> tuple[int, int]:
        return int(self.synthetic.native_size[0]), int(self.synthetic.native_size[1])

    @classmethod
    def conformance_config(cls, tmp_dir: str | os.PathLike) -> SyntheticDataConfig:
        synth = conformance_synthetic(cache_dir=os.path.join(tmp_dir, "synthetic-cache"))
        return cls(grid=_small_grid(), synthetic=synth, image_size=[40, 64])

    def generate_root(self, show_progress: bool = True) -> Path:
        from .writer import ensure_synthetic

        return ensure_synthetic(self, show_progress)


FORMAT = DatasetFormat(
    name="nuscenes",
    summary="nuScenes + SurroundOcc labels (data=nuscenes / data=synthetic)",
    writer="vg3s.data.formats.nuscenes.writer:generate_dataset",
    reader="vg3s.data.formats.nuscenes.reader:open_split",
    grid=GridConfig(voxel_size=1.0),  # the demo grid
    infos="gaussianformer",
    info_builder="vg3s.data.formats.nuscenes.devkit:build_nuscenes_infos",
    written="wrote a synthetic dataset to {root}; train with data=synthetic data.root={root}",
    rank=0,
)
