"""The label id every dataset, loss and metric agree on; torch-free, so :mod:`vg3s.data.labels` (which
re-exports it) stays light."""

__all__ = ["IGNORE_INDEX"]

#: the label of voxels that are left out (outside an evaluation mask, or a dataset's "invalid" marker)
IGNORE_INDEX = 255
