"""The datasets of ``data=example_coarse``: vg3s's synthetic datasets, their labels mapped to the coarse set.

Imported only when the dataset is built (the entry point names the light :mod:`vg3s_example.config`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch.utils.data import Dataset

from vg3s.data.formats.nuscenes.config import SyntheticDataConfig
from vg3s.data.formats.nuscenes.reader import build_nuscenes

from .config import CoarseSyntheticDataConfig
from .labels import COARSE_LABELS, COARSE_OF

__all__ = ["CoarseLabels", "build_coarse"]


class CoarseLabels(Dataset):
    """A vg3s dataset whose items' labels are mapped through :data:`COARSE_OF` (everything else unchanged)."""

    def __init__(self, fine: Any) -> None:
        self.fine, self.labels, self.num_frames = fine, COARSE_LABELS, fine.num_frames

    def __len__(self) -> int:
        return len(self.fine)

    def set_epoch(self, epoch: int) -> None:
        self.fine.set_epoch(epoch)

    def label_grid(self, index: int) -> torch.Tensor:
        return torch.from_numpy(COARSE_OF[self.fine.label_grid(index).numpy()])

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = dict(self.fine[index])
        item["occupancy"] = torch.from_numpy(COARSE_OF[item["occupancy"].numpy()])
        return item


def build_coarse(cfg: CoarseSyntheticDataConfig, image_size: tuple[int, int], seed: int = 0) -> tuple[Dataset, Dataset]:
    """``(train, val)``: the synthetic datasets of the same settings (SurroundOcc labels), relabelled."""
    fine = SyntheticDataConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(SyntheticDataConfig)})
    return tuple(CoarseLabels(ds) for ds in build_nuscenes(fine, image_size, seed))  # type: ignore[return-value]
