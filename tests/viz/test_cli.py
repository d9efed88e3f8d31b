"""``python -m vg3s view RUN_DIR``: the pages it writes and its bad-input messages."""

from __future__ import annotations

import pytest

from vg3s.errors import DataError
from vg3s.viz.cli import main, view


@pytest.fixture
def run_dir(scene, tmp_path):
    run = tmp_path / "run"
    scene.save(run / "predictions" / "scene-0001_scene.npz")
    scene.token = "scene-0002"
    scene.save(run / "predictions" / "scene-0002_scene.npz")
    return run


def test_view_writes_one_page_per_sample_and_prints_them(run_dir, capsys):
    assert main([str(run_dir)]) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(run_dir / "viewer" / f"scene-000{i}.html") for i in (1, 2)]
    out = run_dir / "one.html"
    assert view(run_dir, "scene-0002", out) == [out] and "scene-0002" in out.read_text()


def test_view_bad_input_says_how_to_fix_it(run_dir, tmp_path):
    with pytest.raises(DataError, match="not a directory"):
        view(tmp_path / "nope")
    (tmp_path / "old" / "predictions").mkdir(parents=True)
    (tmp_path / "old" / "predictions" / "a.npy").write_bytes(b"")
    with pytest.raises(DataError, match=r"no viewer data .*predate the viewer.*task=predict ckpt="):
        view(tmp_path / "old")
    with pytest.raises(DataError, match=r"no predicted sample 'scene-9'; its samples are scene-0001, scene-0002"):
        view(run_dir, "scene-9")
    with pytest.raises(DataError, match="--out names one file but .* has 2 samples: add --sample"):
        view(run_dir, out=tmp_path / "x.html")
    with pytest.raises(DataError, match=r"scene-0001: \d+ voxel faces to draw exceed the viewer's limit of 10 .*; s"):
        view(run_dir, max_faces=10)
    assert not (run_dir / "viewer").exists()
