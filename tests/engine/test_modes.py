"""task=eval / task=predict outputs, and the bad-input messages of the engine."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import plyfile
import pytest

from vg3s.data.nuscenes import SURROUNDOCC_LABELS
from vg3s.engine.app import run_task
from vg3s.engine.checkpoint import CheckpointError
from vg3s.errors import DataError

#: the paper's Table 1 column headers after SC IoU and SSC mIoU
TABLE_COLUMNS = ("barrier", "bicycle", "bus", "car", "const. veh.", "motorcycle", "pedestrian", "traffic cone",
                 "trailer", "truck", "drive. suf.", "other flat", "sidewalk", "terrain", "manmade", "vegetation")


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


@pytest.fixture
def trained(tiny_cfg, tmp_path) -> Path:
    run_task(tiny_cfg("train.max_steps=4", "train.eval_every=100", run="train"))
    return tmp_path / "train"


def test_eval_prints_the_table1_layout_and_reproduces_training_metrics(trained, tiny_cfg, tmp_path, capsys):
    run_task(tiny_cfg("task=eval", f"ckpt={trained}", run="eval"))
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith("| Method"))
    assert [c.strip() for c in header.strip("|").split("|")] == ["Method", "SC IoU", "SSC mIoU", *TABLE_COLUMNS]
    assert SURROUNDOCC_LABELS.column_names == TABLE_COLUMNS
    rows = [line.split("|")[1].strip() for line in out.splitlines() if line.startswith("| ") and "Method" not in line]
    assert rows == ["model", "baseline: all_empty", "baseline: most_frequent"]
    ev, tr = _metrics(tmp_path / "eval"), _metrics(trained)
    assert ev["status"] == "ok" and ev["checkpoint"].endswith("last.pt")
    # same weights, same validation split: the same numbers as the end of training
    assert ev["sc_iou"] == pytest.approx(tr["sc_iou"]) and ev["ssc_miou"] == pytest.approx(tr["ssc_miou"])
    assert ev["per_class_iou"] == pytest.approx(tr["per_class_iou"])
    assert (tmp_path / "eval" / "table.md").is_file()


def test_predict_writes_surroundocc_files_and_pictures(trained, tiny_cfg, tmp_path):
    run_task(tiny_cfg("task=predict", f"ckpt={trained / 'checkpoints' / 'last.pt'}", "predict.num_samples=2",
                      run="pred"))
    run = tmp_path / "pred"
    m = _metrics(run)
    assert m["status"] == "ok" and len(m["predictions"]) == 2
    for f in m["predictions"]:
        occ = np.load(f, allow_pickle=False)
        assert occ.ndim == 2 and occ.shape[1] == 4 and occ.dtype == np.int64
        assert (occ[:, :3] >= 0).all() and (occ[:, :3] < np.array([20, 20, 4])).all()
        assert ((occ[:, 3] >= 0) & (occ[:, 3] <= 16)).all()  # empty voxels are not stored
        token = Path(f).stem
        for kind in ("cameras", "bev", "voxels"):
            png = run / "pictures" / f"{token}_{kind}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        # the exports (tests/viz checks their content): the last block's 48 Gaussians, both voxel meshes, the viewer
        gaussians = plyfile.PlyData.read(str(run / "predictions" / f"{token}_gaussians.ply"))["vertex"]
        assert len(gaussians.data) == 48 and gaussians.properties[9].name == "opacity"
        for kind in ("pred", "gt"):
            assert "face" in plyfile.PlyData.read(str(run / "predictions" / f"{token}_voxels_{kind}.ply"))
        assert (run / "viewer" / f"{token}.html") in map(Path, m["viewers"])
    assert (run / "pictures" / "iou_per_class.png").stat().st_size > 1000
    assert 0.0 <= m["sc_iou"] <= 1.0


def test_checkpoint_from_another_configuration_lists_mismatched_keys(trained, tiny_cfg, tmp_path):
    with pytest.raises(CheckpointError) as e:
        run_task(tiny_cfg("task=eval", f"ckpt={trained}", "decoder.dim=16", run="bad"))
    msg = str(e.value)
    assert "does not match this model configuration" in msg and "shape mismatches" in msg
    assert "decoder.anchor_encoder" in msg or "decoder." in msg
    assert "decoder.dim: 32 -> 16" in msg and "model.dim: 32 -> 16" in msg
    assert _metrics(tmp_path / "bad")["status"] == "failed"


def test_eval_without_ckpt_says_how(tiny_cfg):
    with pytest.raises(ValueError, match=r"task=eval needs ckpt=PATH"):
        run_task(tiny_cfg("task=eval"))


def test_missing_dataset_path_says_where_and_how(tmp_path):
    from vg3s.registry.compose import compose

    from .conftest import TINY_MODEL

    missing = tmp_path / "no-nuscenes"
    with pytest.raises(DataError) as e:
        run_task(compose([*TINY_MODEL, "data=nuscenes", f"data.root={missing}", "data.image_size=[28,56]",
                          f"run_dir={tmp_path / 'run'}"]))
    msg = str(e.value)
    assert str(missing) in msg and "data=synthetic" in msg and "generate" in msg
    m = _metrics(tmp_path / "run")
    assert m["status"] == "failed" and "DataError" in m["error"]


def test_a_vfm_checkpoint_mismatch_arrives_as_vg3s_s_message_not_hydra_s_repr(tiny_cfg, tmp_path):
    """Hydra wraps errors of an instantiated target in one long repr with literal \\n; the engine unwraps it."""
    import torch

    from vg3s.engine.build import build_vfm
    from vg3s.vfm.loading import CheckpointMismatchError
    from vg3s.vfm.vggt import build_vggt

    state = {f"aggregator.{k}": v for k, v in build_vggt("tiny", compute_dtype="float32").encoder.state_dict().items()}
    gone = next(iter(state))
    del state[gone]
    torch.save(state, tmp_path / "vggt.pt")
    with pytest.raises(CheckpointMismatchError) as e:
        build_vfm(tiny_cfg(f"vfm.weights={tmp_path / 'vggt.pt'}").vfm)
    msg = str(e.value)
    assert msg.startswith("VGGT checkpoint") and "\n  1 missing keys: " + gone in msg and "\\n" not in msg


def test_the_engine_reports_bad_data_without_a_traceback(synthetic_cache, tmp_path):
    """``python -m vg3s ...`` on a malformed info file: one ``error:`` paragraph, exit status 2."""
    import os
    import subprocess
    import sys

    from vg3s.data.files import save_pickle

    from .conftest import TINY_MODEL

    root = tmp_path / "nusc"
    root.mkdir()
    save_pickle({"infos": {"scene-1": ["not a frame"]}, "metadata": [("scene-1", 0)]},
                root / "nuscenes_infos_train_sweeps_occ.pkl")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "vg3s", *TINY_MODEL, "data=nuscenes", f"data.root={root}",
                           "data.image_size=[28,56]", "data.grid.pc_range=[-20,-20,-4,20,20,4]",
                           "data.grid.voxel_size=2.0", f"run_dir={tmp_path / 'run'}"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and "HYDRA_FULL_ERROR" not in proc.stderr, proc.stderr[-3000:]
    assert "error: info file" in proc.stderr and "the frame is str 'not a frame'" in proc.stderr
    assert _metrics(tmp_path / "run")["status"] == "failed"
