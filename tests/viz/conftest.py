"""Small scenes for the viz tests: a label set with pure, distinct colours (easy to find in a screenshot)."""

from __future__ import annotations

import numpy as np
import pytest

from vg3s.data.labels import LabelSpec
from vg3s.interfaces import VoxelGrid
from vg3s.viz.scene import SampleGaussians, Scene

#: labels 0 noise (ignored), 1 red, 2 green, 3 blue, 4 empty
SPEC = LabelSpec("test-rgb", ("noise", "red", "green", "blue", "empty"),
                 ((90, 90, 90), (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255)), ignore_label=0)
EMPTY = SPEC.empty_label
GRID = VoxelGrid((-8.0, -8.0, -2.0, 8.0, 8.0, 2.0), 1.0)  # 16 x 16 x 4


def gaussians(j: int, seed: int = 0) -> SampleGaussians:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(j, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return SampleGaussians(rng.uniform(-6, 6, (j, 3)).astype(np.float32),
                           rng.uniform(0.2, 0.8, (j, 3)).astype(np.float32),
                           q.astype(np.float32), rng.uniform(0.05, 0.95, j).astype(np.float32),
                           rng.dirichlet(np.ones(SPEC.num_logits), j).astype(np.float32))


@pytest.fixture
def scene() -> Scene:
    """Prediction: a red floor, a green block; ground truth: the floor and a blue block."""
    pred = np.full(GRID.shape, EMPTY, dtype=np.uint8)
    pred[:, :, 0] = 1
    pred[2:6, 9:13, 1:3] = 2
    gt = pred.copy()
    gt[2:6, 9:13, 1:3] = EMPTY
    gt[10:14, 3:7, 1:4] = 3
    cams = [(f"CAM_{i}", np.full((24, 40, 3), 40 * i, dtype=np.uint8)) for i in range(3)]
    return Scene("scene-0001", SPEC, GRID, pred, gt, gaussians(40), cams,
                 {"sc_iou": 0.5, "ssc_miou": float("nan"), "per_class_iou": {"red": 1.0, "green": 0.0, "blue": 0.0}})
