"""vg3s's own dataset plugins (entry points of the group ``vg3s.dataset``; torch-free, like every plugin config).

* ``synthetic`` (the default): the procedurally generated scenes, in the nuScenes + SurroundOcc layout;
* ``nuscenes``: nuScenes cameras + SurroundOcc labels (the paper's setting);
* ``occ3d_nuscenes``: nuScenes cameras + Occ3D labels, camera-mask mIoU and RayIoU;
* ``kitti360_sscbench``: SSCBench-KITTI-360, one camera.

Each is a :class:`~vg3s.data.configs.DataConfig`: its settings, its builder (``_target_``, in
:mod:`vg3s.data.builder`), its labels and a ``conformance_config`` for :func:`vg3s.testing.check_dataset`. The
readers, writers and label sets they name are imported only when used.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from .configs import DataConfig, GridConfig, SurroundOccGridConfig, SyntheticConfig

if TYPE_CHECKING:
    from .labels import LabelSpec

__all__ = ["NuScenesDataConfig", "SyntheticDataConfig", "Occ3DDataConfig", "Kitti360DataConfig"]

#: the demo preset's image size (all built-in datasets)
_DEMO_IMAGES: dict[str, dict[str, Any]] = {"demo": {"image_size": [112, 224]}}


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
    presets: ClassVar[dict[str, dict[str, Any]]] = _DEMO_IMAGES
    layout: ClassVar[str] = ("the nuScenes directory holding samples/CAM_*/ images, the info files {self.train_info} / "
                             "{self.val_info} (`python -m vg3s data infos --root ...`) and the SurroundOcc labels in "
                             "{self.occ_dir}/ (docs/data.md)")

    def label_spec(self) -> LabelSpec:
        from .nuscenes import SURROUNDOCC_LABELS

        return SURROUNDOCC_LABELS

    @property
    def native_size(self) -> tuple[int, int]:
        from .nuscenes import NUSCENES_NATIVE_SIZE

        return NUSCENES_NATIVE_SIZE

    @classmethod
    def conformance_config(cls, tmp_dir: str | os.PathLike) -> NuScenesDataConfig:
        from .synthetic import generate_dataset

        root = os.path.join(tmp_dir, "nuscenes")
        grid = _small_grid()
        generate_dataset(root, _small_synth(), grid, show_progress=False)
        return cls(root=root, grid=grid, image_size=[40, 64], num_workers=0)


def _small_synth(**kw: Any) -> SyntheticConfig:
    return SyntheticConfig(**{"num_train": 2, "num_val": 1, "frames_per_scene": 2, "seed": 5, "native_size": [48, 80],
                              **kw})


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
    presets: ClassVar[dict[str, dict[str, Any]]] = _DEMO_IMAGES
    generates_missing_root: ClassVar[bool] = True

    @property
    def native_size(self) -> tuple[int, int]:
        return int(self.synthetic.native_size[0]), int(self.synthetic.native_size[1])

    @classmethod
    def conformance_config(cls, tmp_dir: str | os.PathLike) -> SyntheticDataConfig:
        synth = _small_synth(cache_dir=os.path.join(tmp_dir, "synthetic-cache"))
        return cls(grid=_small_grid(), synthetic=synth, image_size=[40, 64])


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
        from .occ3d import OCC3D_LABELS

        return OCC3D_LABELS

    @property
    def native_size(self) -> tuple[int, int]:
        from .nuscenes import NUSCENES_NATIVE_SIZE

        return NUSCENES_NATIVE_SIZE

    @classmethod
    def conformance_config(cls, tmp_dir: str | os.PathLike) -> Occ3DDataConfig:
        from .occ3d import write_occ3d_synthetic

        root = write_occ3d_synthetic(os.path.join(tmp_dir, "occ3d"), _small_synth(native_size=[24, 40]), False)
        return cls(root=str(root), image_size=[24, 40], num_workers=0)


@dataclass
class Kitti360DataConfig(DataConfig):
    """``data=kitti360_sscbench``: SSCBench-KITTI-360, the front-left camera only (``S = 1``; docs/datasets.md).

    ``root`` is the KITTI-360 root as SSCBench ships it (``data_2d_raw/<seq>/image_00/data_rect``,
    ``data_2d_raw/<seq>/voxels``, or ``preprocess/labels/<seq>/*_1_1.npy``), with KITTI-360's ``calibration/`` or
    without it (SSCBench's README layout: the benchmark's built-in calibration is used). Labels: SSCBench's 19
    (0 empty, 1 car .. 18 other-object, 255 invalid), which vg3s holds as 0 car .. 17 other-object, 18 empty; 256 x
    256 x 32 voxels of 0.2 m over [0, -25.6, -2, 51.2, 25.6, 4.4] m in the Velodyne frame.

    Attributes:
        train_split / val_split: SSCBench split names (``train`` / ``val`` / ``test``: its sequence lists), or the
            ``manifest.json`` splits of a generated root.
        preprocess_dir: the directory of MonoScene-style preprocessed labels, relative to ``root``.
        apply_r_rect: project through ``R_rect_00`` (KITTI-360's devkit, ``TrVeloToRect``); the default ``false``
            is SSCBench's baseline convention (MonoScene projects with ``P @ inv(cam2velo)``), which numbers comparable
            with SSCBench's published ones need. ``true`` needs ``calibration/perspective.txt``.
    """

    _target_: str = "vg3s.data.builder.build_kitti360"
    name: str = "kitti360_sscbench"
    root: str | None = "data/kitti360"
    train_split: str = "train"
    val_split: str = "val"
    preprocess_dir: str = "preprocess"
    apply_r_rect: bool = False
    grid: GridConfig = field(default_factory=lambda: GridConfig([0.0, -25.6, -2.0, 51.2, 25.6, 4.4], 0.2))
    num_workers: int = 4
    # one wide camera: the demo keeps about KITTI-360's aspect (376 x 1408) at 112 x 448, a multiple of the
    # 14 px and the 16 px patches of every built-in VFM
    presets: ClassVar[dict[str, dict[str, Any]]] = {"demo": {"image_size": [112, 448], "num_workers": 0}}
    layout: ClassVar[str] = ("the SSCBench-KITTI-360 root holding data_2d_raw/<seq>/image_00/data_rect/, "
                             "data_2d_raw/<seq>/voxels/ (and optionally calibration/; docs/datasets.md)")

    def label_spec(self) -> LabelSpec:
        from .kitti360 import KITTI360_LABELS

        return KITTI360_LABELS

    @property
    def native_size(self) -> tuple[int, int]:
        from .kitti360 import KITTI360_IMAGE_SIZE

        return KITTI360_IMAGE_SIZE

    @classmethod
    def conformance_config(cls, tmp_dir: str | os.PathLike) -> Kitti360DataConfig:
        from .kitti360 import write_kitti360_synthetic

        root = write_kitti360_synthetic(os.path.join(tmp_dir, "kitti360"), _small_synth(native_size=[24, 88]), False)
        return cls(root=str(root), image_size=[24, 88], num_workers=0)
