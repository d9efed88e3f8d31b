"""End to end on the other datasets' layouts: train + evaluate + predict on generated Occ3D-nuScenes data (camera
mask, RayIoU) and on generated SSCBench-KITTI-360 data (one camera), as the README shows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vg3s.data.configs import SyntheticConfig
from vg3s.data.kitti360 import write_kitti360_synthetic
from vg3s.data.occ3d import write_occ3d_synthetic
from vg3s.engine.app import run_task

from .conftest import TINY_MODEL

pytestmark = pytest.mark.slow
MODEL = [*TINY_MODEL, "train.max_steps=2", "train.eval_every=100"]


def _synth(native: list[int]) -> SyntheticConfig:
    return SyntheticConfig(num_train=2, num_val=1, frames_per_scene=2, seed=3, native_size=native)


def _run(overrides: list[str], run_dir: Path) -> dict:
    from vg3s.registry.compose import compose

    run_task(compose([*MODEL, f"run_dir={run_dir}", *overrides]))
    return json.loads((run_dir / "metrics.json").read_text())


def test_occ3d_layout_trains_evaluates_with_the_camera_mask_and_rayiou(tmp_path):
    root = write_occ3d_synthetic(tmp_path / "occ3d", _synth([56, 112]), show_progress=False)
    m = _run(["data=occ3d_nuscenes", f"data.root={root}", "data.image_size=[28,56]"], tmp_path / "run")
    assert m["status"] == "ok" and m["dataset"] == "occ3d_nuscenes" and m["steps"] == 2
    assert len(m["per_class_iou"]) == 17 and "others" in m["per_class_iou"] and "free" not in m["per_class_iou"]
    assert 0.0 <= m["rayiou"] <= 1.0 and {"rayiou@1", "rayiou@2", "rayiou@4"} <= set(m)
    assert "rayiou" not in m["baselines"]["all_empty"] and m["baselines"]["all_empty"]["sc_iou"] == 0.0
    table = (tmp_path / "run" / "table.md").read_text()
    assert table.startswith("| Method | SC IoU | SSC mIoU | RayIoU | others | barrier |")
    # the PLYs and the viewer are tests/viz's: here the 200 x 200 x 16 grid would only make their files
    ev = _run(["data=occ3d_nuscenes", f"data.root={root}", "data.image_size=[28,56]", "task=predict",
               "predict.ply=false", "predict.viewer=false", f"ckpt={tmp_path / 'run'}"], tmp_path / "pred")
    (pred,) = ev["predictions"]
    rows = np.load(pred)
    assert rows.shape[1] == 4 and rows[:, 3].max() < 17  # Occ3D ids, free (17) not stored


def test_kitti360_layout_runs_with_one_camera_and_writes_sscbench_ids(tmp_path):
    root = write_kitti360_synthetic(tmp_path / "k360", _synth([40, 144]), show_progress=False)
    common = ["data=kitti360_sscbench", f"data.root={root}", "data.image_size=[28,98]"]
    m = _run(common, tmp_path / "run")
    assert m["status"] == "ok" and m["dataset"] == "kitti360_sscbench" and m["image_size"] == [28, 98]
    assert len(m["per_class_iou"]) == 18 and "car" in m["per_class_iou"] and "empty" not in m["per_class_iou"]
    assert "rayiou" not in m
    ev = _run([*common, "task=predict", "predict.ply=false", "predict.viewer=false", f"ckpt={tmp_path / 'run'}"],
              tmp_path / "pred")
    (pred,) = ev["predictions"]
    assert Path(pred).name.startswith("2013_05_28_drive_")  # the sample token's '/' is not a directory
    rows = np.load(pred)
    assert rows[:, 3].min() >= 1 and rows[:, 3].max() <= 18  # SSCBench ids: 0 (empty) is never stored
    assert (tmp_path / "pred" / "pictures").is_dir()
