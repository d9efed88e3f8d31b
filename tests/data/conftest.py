"""Fixtures shared by the data tests (helpers live in ``synth_helpers``)."""

from __future__ import annotations

import pytest
from synth_helpers import PC_RANGE, VOXEL, tiny_grid, tiny_synth

from vg3s.data.synthetic import generate_dataset
from vg3s.interfaces import VoxelGrid


@pytest.fixture(scope="session")
def grid() -> VoxelGrid:
    return VoxelGrid(PC_RANGE, VOXEL)


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """A generated dataset root (train: 2 scenes / 3 samples, val: 1 scene / 2 samples). Do not modify."""
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, tiny_synth(), tiny_grid(), show_progress=False)
    return root
