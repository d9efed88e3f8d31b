"""The Python API builds what the command line builds, through the same composition and checks."""

from __future__ import annotations

import subprocess
import sys
import warnings

import pytest
import torch

import vg3s
from vg3s.engine.build import build_model
from vg3s.engine.checkpoint import load_checkpoint, trainable_state_dict
from vg3s.engine.tasks import seed_everything
from vg3s.errors import ConfigError
from vg3s.interfaces import VFM, Adapter
from vg3s.registry.compose import compose

#: a small demo model (fewer Gaussians, one block)
SMALL = {"decoder.num_gaussians": 64, "decoder.num_random": 16, "decoder.num_blocks": 1, "decoder.dim": 32,
         "decoder.ffn_dim": 64, "decoder.depth_bins": 16, "data.image_size": [28, 56]}


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args, **kwargs)


def test_create_model_equals_the_command_lines_model():
    """Same settings, same seed: the API's model is the one the CLI's composition builds, tensor for tensor."""
    model = _quiet(vg3s.create_model, "vggt", "hgfa", preset="demo", overrides=SMALL, seed=3)
    cli = ["+vfm=vggt", "+adapter=hgfa", "preset=demo", "decoder.num_gaussians=64", "decoder.num_random=16",
           "decoder.num_blocks=1", "decoder.dim=32", "decoder.ffn_dim=64", "decoder.depth_bins=16",
           "data.image_size=[28,56]"]
    seed_everything(3)
    ref, _ = _quiet(build_model, compose(cli))
    a, b = model.state_dict(), ref.state_dict()
    assert a.keys() == b.keys() and len(a) > 100
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_create_model_equals_a_trained_runs_initial_weights(tmp_path):
    """The real command line: a run whose single step cannot move the weights checkpoints the API's model."""
    cache, run = tmp_path / "cache", tmp_path / "run"
    data = {"data.synthetic.num_train": 1, "data.synthetic.num_val": 1, "data.synthetic.frames_per_scene": 1,
            "data.synthetic.native_size": [56, 112], "data.synthetic.cache_dir": str(cache)}
    args = [f"{k}={v}".replace(" ", "") for k, v in {**SMALL, **data}.items()]
    out = subprocess.run([sys.executable, "-m", "vg3s", "+vfm=vggt", "+adapter=hgfa", *args, "seed=5",
                          "train.max_steps=1", "train.lr=1e-30", "train.warmup_start_lr=1e-30",
                          "train.weight_decay=0", "train.grad_clip=null", "eval.baselines=false",
                          "train.tensorboard=false", f"run_dir={run}"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    saved = load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    model = _quiet(vg3s.create_model, "vggt", "hgfa", preset="demo", overrides={**SMALL, **data}, seed=5)
    ours = trainable_state_dict(model)
    assert ours.keys() == saved.keys()
    assert all(torch.allclose(ours[k], saved[k], rtol=0, atol=1e-12) for k in ours)


def test_create_vfm_and_adapter_and_list_plugins():
    vfm = _quiet(vg3s.create_vfm, "dinov2", preset="demo", frozen=True)
    assert isinstance(vfm, VFM) and vfm.variant == "deep" and vfm.frozen
    adapter = _quiet(vg3s.create_adapter, "hgfa", vfm, image_size=(28, 56), preset="demo", out_dim=32, groups=2)
    assert isinstance(adapter, Adapter) and adapter.pyramid.num_levels == 2 and adapter.pyramid.dim == 32
    names = {p.name for p in vg3s.list_plugins("vfm")}
    assert {"vggt", "dggt", "dvgt", "dinov2", "dinov3", "resnet101"} <= names


def test_bad_settings_are_reported_as_on_the_command_line():
    with pytest.raises(ConfigError) as e:
        vg3s.create_model("vggt", "hgfa", overrides={"train.lr": "abc", "train.epoks": 3, "data.nope": 1})
    msg = str(e.value)
    assert "invalid command line (3 problems)" in msg and "train.epoks" in msg and "data.nope" in msg
    with pytest.raises(vg3s.errors.PluginError, match="no vfm plugin named 'vggtt'"):
        vg3s.create_vfm("vggtt")


def test_importing_vg3s_does_not_load_torch():
    code = "import sys, vg3s; assert 'torch' not in sys.modules; print(vg3s.create_model.__module__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
