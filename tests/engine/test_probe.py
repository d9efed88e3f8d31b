"""``python -m vg3s probe`` and its report: one VFM forward, its token layout and timing."""

from __future__ import annotations

import warnings

import pytest
import torch

from vg3s.engine.probe import main, probe_vfm
from vg3s.interfaces import ContractError
from vg3s.vfm.dinov2 import build_dinov2
from vg3s.vfm.dvgt import build_dvgt

TINY_DATA = ["data.synthetic.num_train=1", "data.synthetic.num_val=1", "data.synthetic.frames_per_scene=1",
             "data.synthetic.native_size=[56,112]", "data.image_size=[28,56]",
             "data.grid.pc_range=[-20,-20,-4,20,20,4]", "data.grid.voxel_size=2.0"]


def test_probe_reports_token_layout(tmp_path, capsys):
    rc = main(["+vfm=vggt", "vfm.variant=tiny", f"data.synthetic.cache_dir={tmp_path}", *TINY_DATA])
    out = capsys.readouterr().out
    assert rc == 0
    assert "images [1, 1, 6, 3, 28, 56]" in out and "N = 4 layers" in out and "VGGT (tiny)" in out
    assert "grid 2x4 (L = 2*4 = 8, ok)" in out and "D = 128" in out and "matches" in out


def test_probe_needs_a_vfm(capsys):
    assert main(["data.image_size=[28,56]"]) == 2
    assert "+vfm=NAME" in capsys.readouterr().err


def _quiet(build, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random init, emulated bf16
        return build(variant="tiny", **kw)


def test_probe_reports_shapes_grids_strides_and_timing():
    vfm = _quiet(build_dvgt, compute_dtype="bfloat16")
    report = probe_vfm(vfm, torch.rand(1, 2, 3, 3, 32, 80))
    assert "DVGT (tiny)" in report and "frozen=True" in report and "compute_dtype=bfloat16" in report
    assert "T=2 frames, S=3 cameras, 32x80 px" in report
    assert "layers 0-3" in report and "[1, 3, 10, 192]" in report and "grid 2x5 (L = 2*5 = 10, ok)" in report
    assert "stride 16" in report and "matches" in report and "forward:" in report and " s on cpu" in report


def test_probe_checks_the_image_size_first():
    with pytest.raises(ContractError, match="resize or crop"):
        probe_vfm(_quiet(build_dinov2), torch.rand(1, 1, 2, 3, 28, 15))
