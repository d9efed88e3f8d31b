"""Shared tiny synthetic dataset for the data tests (40 x 40 x 8 grid at 1 m, 48 x 80 cameras)."""

from __future__ import annotations

import pytest

from vg3s.data.config import GridConfig, SyntheticConfig
from vg3s.data.synthetic import generate_dataset
from vg3s.interfaces import VoxelGrid

PC_RANGE = (-20.0, -20.0, -4.0, 20.0, 20.0, 4.0)
VOXEL = 1.0
NATIVE = (48, 80)
SEED = 5


def tiny_synth(**kw) -> SyntheticConfig:
    base = dict(num_train=3, num_val=2, frames_per_scene=2, seed=SEED, native_size=list(NATIVE))
    base.update(kw)
    return SyntheticConfig(**base)


def tiny_grid() -> GridConfig:
    return GridConfig(pc_range=list(PC_RANGE), voxel_size=VOXEL)


@pytest.fixture(scope="session")
def grid() -> VoxelGrid:
    return VoxelGrid(PC_RANGE, VOXEL)


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """A generated dataset root (train: 2 scenes / 3 samples, val: 1 scene / 2 samples). Do not modify."""
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, tiny_synth(), tiny_grid(), show_progress=False)
    return root
