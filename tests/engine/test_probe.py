"""``python -m vg3s probe``: one VFM forward on a synthetic sample, reported."""

from __future__ import annotations

from vg3s.engine.probe import main

TINY_DATA = ["data.synthetic.num_train=1", "data.synthetic.num_val=1", "data.synthetic.frames_per_scene=1",
             "data.synthetic.native_size=[56,112]", "data.image_size=[28,56]",
             "data.grid.pc_range=[-20,-20,-4,20,20,4]", "data.grid.voxel_size=2.0"]


def test_probe_reports_token_layout(tmp_path, capsys):
    rc = main(["+vfm=vggt", f"data.synthetic.cache_dir={tmp_path}", *TINY_DATA])
    out = capsys.readouterr().out
    assert rc == 0
    assert "images [1, 1, 6, 3, 28, 56]" in out and "N = 4 layers" in out
    assert "grid 2x4 (L = 2*4 = 8, ok)" in out and "D = 128" in out and "matches" in out


def test_probe_needs_a_vfm(capsys):
    assert main(["data.image_size=[28,56]"]) == 2
    assert "+vfm=NAME" in capsys.readouterr().err
