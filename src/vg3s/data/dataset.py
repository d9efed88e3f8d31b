"""Re-exports of the dataset item contract (now :mod:`vg3s.data.multiview`) and the nuScenes format's dataset
(:mod:`vg3s.data.formats.nuscenes.reader`), for older imports."""

from .formats.nuscenes.reader import OccupancyDataset
from .multiview import MultiViewDataset, collate_batch

__all__ = ["MultiViewDataset", "OccupancyDataset", "collate_batch"]
