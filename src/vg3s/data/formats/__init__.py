"""Dataset formats: one sub-package per on-disk layout vg3s reads (and writes the synthetic world in).

Every format is the same few modules::

    formats/<name>/labels.py   its label set and label files (torch-free)
    formats/<name>/reader.py   its datasets (items as :mod:`vg3s.data.multiview` describes) and their builder
    formats/<name>/writer.py   the synthetic world in its layout
    formats/<name>/config.py   its dataset plugin configs (torch-free; the ``vg3s.dataset`` entry points' classes)
                               and ``FORMAT``, its :class:`DatasetFormat`

plus what the layout needs besides (``nuscenes/infos.py`` the GaussianFormer info files, ``occ3d/infos.py`` the
BEVDet ones, ``kitti360/calib.py`` the calibration). :func:`dataset_formats` finds every sub-package's ``FORMAT``,
so ``python -m vg3s data generate / show / infos`` offer a new format without being edited. The synthetic world
itself (:mod:`vg3s.data.world`, :mod:`vg3s.data.render`, :mod:`vg3s.data.export`) is no format: it is the source
every format's writer renders, and ``data=synthetic`` is the nuScenes format on a generated root.
"""

from __future__ import annotations

import pkgutil
from dataclasses import dataclass
from importlib import import_module
from typing import Any

from vg3s.data.configs import GridConfig
from vg3s.errors import DataError

__all__ = ["DatasetFormat", "ShowOptions", "DEFAULT_FORMAT", "dataset_formats", "get_format"]

#: the layout ``data generate`` / ``show`` use without ``--format``
DEFAULT_FORMAT = "nuscenes"


@dataclass(frozen=True)
class ShowOptions:
    """What ``data show`` gives a format's reader besides the root and the split (each format reads what applies).

    Attributes:
        info: the info file (``None``: the split's standard name).
        occ_dir: the label directory of layouts that name one.
        pc_range / voxel_size: the label grid of layouts without a fixed one (``None``: the manifest's, else the
            default).
    """

    info: str | None = None
    occ_dir: str = "surroundocc/samples"
    pc_range: tuple[float, ...] | None = None
    voxel_size: float | None = None


@dataclass(frozen=True)
class DatasetFormat:
    """A dataset layout and what the data CLI does with it (functions named ``"module:function"``, imported when
    used, so listing the formats imports no torch).

    Attributes:
        name: the ``--format`` value.
        summary: its line in ``--help``.
        writer: writes the synthetic world in this layout, ``writer(root, synth: SyntheticConfig[, grid:
            GridConfig]) -> Path`` (the grid only where :attr:`grid` is set).
        reader: one split for ``data show``, ``reader(root: Path, split: str, options: ShowOptions) -> dataset``.
        grid: ``generate``'s default label grid, or ``None`` where the layout fixes it (``--pc-range`` /
            ``--voxel-size`` are then refused).
        native_size: ``(H, W)`` ``generate`` renders by default (``None``: ``SyntheticConfig``'s).
        infos: the ``data infos --format`` value that builds this layout's info files from a raw nuScenes root with
            ``info_builder(root, version, out_dir, infos) -> {split: path}``; ``None``: no such builder.
        written: what ``generate`` prints (formatted with ``root`` and ``name``).
        rank: the position among the ``--format`` choices.
    """

    name: str
    summary: str
    writer: str
    reader: str
    grid: GridConfig | None = None
    native_size: tuple[int, int] | None = None
    infos: str | None = None
    info_builder: str | None = None
    written: str = "wrote a synthetic dataset in {name} layout to {root}"
    rank: int = 100

    def load(self, what: str) -> Any:
        """The function named by the field ``what`` (``writer``, ``reader``, ``info_builder``)."""
        module, _, attr = getattr(self, what).partition(":")
        return getattr(import_module(module), attr)


def dataset_formats() -> dict[str, DatasetFormat]:
    """``{name: format}`` of every sub-package's ``config.FORMAT``, in :attr:`DatasetFormat.rank` order."""
    found = []
    for info in pkgutil.iter_modules(__path__):
        if info.ispkg:
            fmt = getattr(import_module(f"{__name__}.{info.name}.config"), "FORMAT", None)
            if isinstance(fmt, DatasetFormat):
                found.append(fmt)
    return {f.name: f for f in sorted(found, key=lambda f: (f.rank, f.name))}


def get_format(name: str) -> DatasetFormat:
    """The format ``name``, or a :class:`~vg3s.errors.DataError` listing the known ones."""
    formats = dataset_formats()
    if name not in formats:
        raise DataError(f"unknown dataset format {name!r}; use one of {sorted(formats)}")
    return formats[name]
