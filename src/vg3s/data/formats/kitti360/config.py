"""The SSCBench-KITTI-360 format's dataset plugin (torch-free): ``kitti360_sscbench``, and its :data:`FORMAT`."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from vg3s.data.configs import DataConfig, GridConfig, conformance_synthetic
from vg3s.data.formats import DatasetFormat

if TYPE_CHECKING:
    from vg3s.data.labels import LabelSpec

__all__ = ["Kitti360DataConfig", "FORMAT"]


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
        from .labels import KITTI360_LABELS

        return KITTI360_LABELS

    @property
    def native_size(self) -> tuple[int, int]:
        from .labels import KITTI360_IMAGE_SIZE

        return KITTI360_IMAGE_SIZE

    @classmethod
    def conformance_config(cls, tmp_dir: str | os.PathLike) -> Kitti360DataConfig:
        from .writer import write_kitti360_synthetic

        synth = conformance_synthetic(native_size=[24, 88])
        root = write_kitti360_synthetic(os.path.join(tmp_dir, "kitti360"), synth, False)
        return cls(root=str(root), image_size=[24, 88], num_workers=0)


FORMAT = DatasetFormat(
    name="kitti360",
    summary="SSCBench-KITTI-360 (one camera; data=kitti360_sscbench)",
    writer="vg3s.data.formats.kitti360.writer:write_kitti360_synthetic",
    reader="vg3s.data.formats.kitti360.reader:open_split",
    native_size=(376, 1408),  # SSCBench's images (MonoScene assumes this size)
    rank=2,
)
