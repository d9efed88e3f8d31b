"""The VFM weights shipped in vg3s/weights: hashes, provenance, strict loading, the demo-default resolver."""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch

from vg3s import weights as W
from vg3s.engine.build import build_vfm
from vg3s.errors import CheckpointError
from vg3s.registry.compose import compose
from vg3s.vfm.loading import read_state_dict
from vg3s.vfm.pretrain.data import PRETRAIN_SEED

ENTRIES = W.manifest()["weights"]
SHIPPED = {(e["family"], e["variant"], e["objective"]): e for e in ENTRIES}
#: the official layout prefix of each family's full-model file
PREFIX = {"vggt": "aggregator.", "dggt": "aggregator.", "dvgt": "aggregator.", "dinov2": "", "dinov3": ""}


def test_the_demo_vfms_are_shipped():
    assert SHIPPED[("vggt", "tiny", "geometry")]["labels_used"] is True
    control = SHIPPED[("dinov2", "tiny", "supervised-2d")]
    assert control["control"] is True and control["labels_used"] is True


@pytest.mark.parametrize("e", ENTRIES, ids=lambda e: e["file"])
def test_file_matches_its_manifest_hash_and_is_small(e):
    path = W.WEIGHTS_DIR / e["file"]
    assert W.sha256_of(path) == e["sha256"]
    assert path.stat().st_size == e["bytes"] < 8 * 2**20


@pytest.mark.parametrize("e", ENTRIES, ids=lambda e: e["file"])
def test_manifest_records_how_the_file_was_made(e):
    assert e["command"].startswith("python -m vg3s pretrain ") and f"--vfm {e['family']}" in e["command"]
    assert e["seeds"]["scene_seed"] == PRETRAIN_SEED and "train_seed" in e["seeds"]
    assert e["steps"] > 0 and e["final_losses"] and all(math.isfinite(v) for v in e["final_losses"].values())
    assert e["date"][:2] == "20"


@pytest.mark.parametrize("e", ENTRIES, ids=lambda e: e["file"])
def test_loads_strictly_through_vfm_weights(e):
    """``+vfm=<family> vfm.weights=PATH`` at demo scale builds the VFM with exactly the file's tensors."""
    path = W.default_weights(e["family"], e["variant"], objective=e["objective"])
    cfg = compose([f"+vfm={e['family']}", "+adapter=hgfa", f"vfm.variant={e['variant']}", f"vfm.weights={path}",
                   "vfm.compute_dtype=float32"])
    vfm = build_vfm(cfg.vfm)
    state = read_state_dict(path)
    prefix = PREFIX[e["family"]]
    assert set(state) == {prefix + k for k in vfm.encoder.state_dict()}
    for k, v in vfm.encoder.state_dict().items():
        torch.testing.assert_close(v, state[prefix + k].float(), rtol=0, atol=0)


def test_demo_default_resolves_to_the_shipped_file():
    assert W.default_weights("vggt", "tiny") == str(W.WEIGHTS_DIR / SHIPPED[("vggt", "tiny", "geometry")]["file"])
    assert W.default_weights("vggt", "small") is None  # nothing shipped: the builder keeps its random-init warning
    assert W.default_weights("dinov3", "tiny") is None


def test_a_damaged_or_missing_file_is_refused(tmp_path):
    e = SHIPPED[("vggt", "tiny", "geometry")]
    shutil.copy(W.WEIGHTS_DIR / W.MANIFEST_NAME, tmp_path / W.MANIFEST_NAME)
    data = bytearray((W.WEIGHTS_DIR / e["file"]).read_bytes())
    data[-1] ^= 0xFF
    (tmp_path / e["file"]).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="do not match the sha256"):
        W.default_weights("vggt", "tiny", weights_dir=tmp_path)
    (tmp_path / e["file"]).unlink()
    with pytest.raises(CheckpointError, match="missing"):
        W.default_weights("vggt", "tiny", weights_dir=tmp_path)
    (tmp_path / W.MANIFEST_NAME).write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        W.manifest(tmp_path)
    (tmp_path / W.MANIFEST_NAME).write_text(json.dumps({"weights": "x"}))
    with pytest.raises(CheckpointError, match="no 'weights' list"):
        W.manifest(tmp_path)


def _demo_preset(family: str) -> dict:
    from vg3s.vfm import configs

    cls = {"vggt": configs.VGGTConfig, "dvgt": configs.DVGTConfig, "dinov2": configs.DINOv2Config,
           "dinov3": configs.DINOv3Config}[family]
    return cls.presets.get("demo", {})


@pytest.mark.parametrize("family", ["vggt", "dvgt", "dinov2", "dinov3"])
def test_demo_scale_builds_the_shipped_weights_by_default(family):
    """``+vfm=<family>`` at demo scale, no ``vfm.weights``: the family's own shipped file (never a control such as
    supervised-2d), or the random-init warning when none is shipped for the demo variant; ``vfm.weights=null``:
    random."""
    preset = _demo_preset(family)
    assert preset.get("weights") == W.DEMO
    e = W.entry(family, preset["variant"])
    if e is None:
        with pytest.warns(UserWarning, match="RANDOMLY INITIALISED"):
            build_vfm(compose([f"+vfm={family}", "+adapter=hgfa"]).vfm)
        return
    assert not e["control"]
    state = read_state_dict(W.WEIGHTS_DIR / e["file"])
    vfm = build_vfm(compose([f"+vfm={family}", "+adapter=hgfa", "vfm.compute_dtype=float32"]).vfm)
    for k, v in vfm.encoder.state_dict().items():
        torch.testing.assert_close(v, state[PREFIX[family] + k].float(), rtol=0, atol=0)
    with pytest.warns(UserWarning, match="RANDOMLY INITIALISED"):
        build_vfm(compose([f"+vfm={family}", "+adapter=hgfa", "vfm.weights=null"]).vfm)


def test_the_control_is_reached_only_by_name():
    """``vfm.weights=demo:supervised-2d`` builds the control's tensors; an objective nothing was shipped for is a
    clear error."""
    e = SHIPPED[("dinov2", "tiny", "supervised-2d")]
    state = read_state_dict(W.WEIGHTS_DIR / e["file"])
    vfm = build_vfm(compose(["+vfm=dinov2", "+adapter=hgfa", "vfm.variant=tiny", "vfm.weights=demo:supervised-2d",
                             "vfm.compute_dtype=float32"]).vfm)
    for k, v in vfm.encoder.state_dict().items():
        torch.testing.assert_close(v, state[k].float(), rtol=0, atol=0)
    with pytest.raises(Exception, match="ships no DINOv2 'tiny' weights trained with 'dinov3-ssl'"):
        build_vfm(compose(["+vfm=dinov2", "+adapter=hgfa", "vfm.variant=tiny", "vfm.weights=demo:dinov3-ssl"]).vfm)


@pytest.mark.parametrize("e", [e for e in ENTRIES if e["family"] in ("dinov2", "dinov3")], ids=lambda e: e["file"])
def test_shipped_dino_weights_saw_no_label_unless_named_a_control(e):
    """The DINOv2 / DINOv3 rows must be self-supervised: every shipped file of those families is either trained with
    its family's SSL objective (``labels_used: false``) or the label-supervised control, marked and named as such."""
    from vg3s.vfm.pretrain.loop import DEFAULT_OBJECTIVE

    if e["control"]:
        assert e["objective"] in W.CONTROL_OBJECTIVES and e["labels_used"] is True
        assert e["objective"] in e["file"]
    else:
        assert e["objective"] == DEFAULT_OBJECTIVE[e["family"]] and e["objective"].endswith("-ssl")
        assert e["labels_used"] is False
        assert f"--vfm {e['family']}" in e["command"] and "supervised" not in e["command"]
