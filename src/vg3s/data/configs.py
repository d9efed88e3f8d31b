"""Config dataclasses of the data subsystem (torch-free; the Hydra group ``data``, the plugin group ``vg3s.dataset``).

A dataset is a plugin like a VFM or an adapter: an entry point in the group ``vg3s.dataset`` naming a subclass
of :class:`DataConfig`, chosen with ``data=NAME``. The class holds the dataset's settings (its defaults the
paper's, ``presets["demo"]`` what the demo preset substitutes), names its builder in ``_target_`` (called as
``builder(cfg, image_size=(H, W), seed=s)``, returning ``(train, val)`` datasets whose items follow
:mod:`vg3s.data.multiview`) and answers :meth:`DataConfig.label_spec` (its :class:`~vg3s.data.labels.LabelSpec`)
and :attr:`DataConfig.native_size`. vg3s's own dataset plugins are in :mod:`vg3s.data.formats`; this module
holds the base class, the grid and the synthetic generator's settings.

:func:`to_data_config` turns the composed ``data`` node (or a mapping) into its checked dataclass.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from vg3s.errors import ConfigError
from vg3s.registry.schema import Node, structured

if TYPE_CHECKING:
    from .labels import LabelSpec

__all__ = ["GridConfig", "SurroundOccGridConfig", "SyntheticConfig", "DataConfig", "to_data_config",
           "conformance_synthetic"]

@dataclass
class GridConfig(Node):
    """Voxel grid of the labels (in the dataset's label frame); the paper's default is 200 x 200 x 16 at 0.5 m."""

    pc_range: list[float] = field(default_factory=lambda: [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0])
    voxel_size: float = 0.5

    def problems(self) -> list[str]:
        p = []
        if len(self.pc_range) != 6 or any(self.pc_range[a + 3] <= self.pc_range[a] for a in range(3)):
            p.append(f"pc_range: must be [x_min, y_min, z_min, x_max, y_max, z_max] with max > min, "
                     f"got {list(self.pc_range)}")
        if self.voxel_size <= 0:
            p.append(f"voxel_size: must be > 0, got {self.voxel_size}")
        return p


@dataclass
class SurroundOccGridConfig(GridConfig):
    """The SurroundOcc grid (200 x 200 x 16 at 0.5 m in the LiDAR frame) of ``nuscenes`` and ``synthetic``.

    The demo preset: 48 x 48 x 8 voxels of 1 m around the ego car, the part of a synthetic scene the demo's
    112 x 224 cameras resolve (the generator needs at least +-18 m). Datasets whose label files fix the grid
    (Occ3D, SSCBench) have no demo grid.
    """

    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "demo": {"pc_range": [-24.0, -24.0, -5.0, 24.0, 24.0, 3.0], "voxel_size": 1.0}}


@dataclass
class SyntheticConfig(Node):
    """Built-in procedurally generated surround-view dataset.

    Attributes:
        num_train / num_val: number of key frames (samples) per split.
        frames_per_scene: consecutive key frames per scene (the ego drives on between them).
        seed: base seed; split ``train`` uses scenes ``(seed, 0..)``, ``val`` uses ``(seed + 1_000_003, 0..)``.
        native_size: ``[H, W]`` the cameras are rendered at.
        cache_dir: where generated splits are kept, one sub-directory per hash of the generation parameters.
    """

    num_train: int = 96
    num_val: int = 24
    frames_per_scene: int = 4
    seed: int = 0
    native_size: list[int] = field(default_factory=lambda: [144, 256])
    cache_dir: str = "~/.cache/vg3s/synthetic"

    def problems(self) -> list[str]:
        p = []
        if self.num_train < 1 or self.num_val < 1 or self.frames_per_scene < 1:
            p.append(f"num_train, num_val and frames_per_scene must be >= 1, got {self.num_train}, {self.num_val}, "
                     f"{self.frames_per_scene}")
        if len(self.native_size) != 2 or min(self.native_size) < 8:
            p.append(f"native_size: must be [H, W] with both >= 8, got {list(self.native_size)}")
        return p


@dataclass
class DataConfig(Node):
    """What every dataset plugin's config has; subclass it (and set ``_target_``, ``name``) for a new dataset.

    Attributes:
        _target_: the builder, ``builder(cfg, image_size, seed) -> (train, val)``.
        name: the plugin name (``data=NAME``).
        root: the dataset root.
        image_size: ``[H, W]`` after resize + crop, or ``None`` to let the VFM choose
            (``VFM.preferred_image_size(native size)``).
        grid: the label voxel grid (it must match the label files).
        photometric: random brightness / contrast / saturation / hue in training (the reference's
            ``PhotoMetricDistortionMultiViewImage`` without its channel swap).
        flip: random horizontal flip in training, one draw per sample for all its cameras and frames
            (the reference's ``rand_flip``; ``lidar2img`` is updated so the geometry stays right).
        num_frames: ``T``, key frames per sample: the current one and the ``T - 1`` before it in its
            scene, for temporal VFMs (DVGT attends over all of them, at most 48); per-frame VFMs read only the
            current frame, so keep 1 for them.
        num_workers: DataLoader worker processes.
    """

    _target_: str = ""
    name: str = ""
    root: str | None = None
    image_size: list[int] | None = None
    grid: GridConfig = field(default_factory=GridConfig)
    photometric: bool = True
    flip: bool = False
    num_frames: int = 1
    num_workers: int = 0
    #: what ``root`` must hold (named when it is missing; ``{self.field}`` is formatted with the config)
    layout: ClassVar[str] = "the dataset directory"
    #: a ``root`` that does not exist is generated (the synthetic data) rather than an error
    generates_missing_root: ClassVar[bool] = False

    def problems(self) -> list[str]:
        p = []
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) <= 0):
            p.append(f"image_size: must be [H, W] with positive values or null, got {list(self.image_size)}")
        if self.num_frames < 1:
            p.append(f"num_frames: must be >= 1 (key frames per sample), got {self.num_frames}")
        if self.num_workers < 0:
            p.append(f"num_workers: must be >= 0, got {self.num_workers}")
        return p

    def label_spec(self) -> LabelSpec:
        """The dataset's labels (class names, colours, empty / ignored ids, mIoU classes, CE weights, cameras)."""
        raise NotImplementedError(f"{type(self).__name__} must define label_spec()")

    @property
    def native_size(self) -> tuple[int, int]:
        """``(H, W)`` of the images on disk before resize / crop."""
        raise NotImplementedError(f"{type(self).__name__} must define native_size")

    def generate_root(self, show_progress: bool = True) -> str | os.PathLike:
        """The root of a :attr:`generates_missing_root` dataset, generated if it is missing."""
        raise NotImplementedError(f"{type(self).__name__} sets generates_missing_root but defines no generate_root()")

    def resolved_root(self) -> str | None:
        return None if self.root is None else os.path.expanduser(str(self.root))

    @classmethod
    def conformance_config(cls, tmp_dir: str | os.PathLike) -> DataConfig:
        """A config of this dataset on a few samples it writes under ``tmp_dir`` (seconds), for
        :func:`vg3s.testing.check_dataset`; vg3s's suite runs it for every discovered dataset plugin."""
        raise NotImplementedError(f"{cls.__name__} defines no conformance_config(tmp_dir)")

    def require_root(self) -> str:
        """:meth:`resolved_root`, or a :class:`~vg3s.errors.DataError` describing :attr:`layout` when it is unset
        or absent."""
        from vg3s.errors import DataError

        root = self.resolved_root()
        if root is None or not os.path.isdir(root):
            what = "needs data.root" if root is None else f"root {root} does not exist"
            raise DataError(f"data={self.name} {what}: {self.layout.format(self=self)}. Set data.root=..., or use "
                            "data=synthetic (generated automatically; `python -m vg3s data generate --format ...` "
                            "writes it in other datasets' layouts)")
        return root


def conformance_synthetic(**overrides: Any) -> SyntheticConfig:
    """The generator settings of the built-in datasets' :meth:`DataConfig.conformance_config`: a few small samples."""
    return SyntheticConfig(**{"num_train": 2, "num_val": 1, "frames_per_scene": 2, "seed": 5, "native_size": [48, 80],
                              **overrides})


def to_data_config(cfg: Any) -> DataConfig:
    """A checked :class:`DataConfig` (of ``cfg``'s dataset plugin class) from itself, a mapping or a ``DictConfig``.

    The class is the ``vg3s.dataset`` plugin named by ``cfg.name`` (``synthetic`` when absent).

    Raises:
        ConfigError: every unknown key, value of the wrong type and broken value rule at once, with its full
            key (``data.grid.voxel_size``).
        PluginError: no dataset plugin of that name (with close matches).
    """
    if isinstance(cfg, DataConfig):
        return cfg.check("data")
    from vg3s.registry import load_config_class

    name = (cfg.get("name") if hasattr(cfg, "get") else None) or "synthetic"
    cls = load_config_class("dataset", str(name))
    if not issubclass(cls, DataConfig):
        raise ConfigError(f"data.name: dataset plugin {name!r} ({cls.__module__}.{cls.__qualname__}) is not a "
                          "vg3s.data.configs.DataConfig subclass")
    return structured(cls, cfg, "data")
