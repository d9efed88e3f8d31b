"""Pretraining of small VFMs on synthetic views: data geometry, losses, heads, the CLI end to end, resume."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch
from vfm_helpers import interrupted

from vg3s import weights as W
from vg3s.data.render import render_view
from vg3s.data.synthetic import GENERATOR_VERSION, scene_seed
from vg3s.data.world import generate_scene
from vg3s.vfm.loading import read_state_dict
from vg3s.vfm.pretrain import cli, loop
from vg3s.vfm.pretrain.data import PRETRAIN_SEED, PoolSpec, check_disjoint, point_maps, pose_encoding, render_sample
from vg3s.vfm.pretrain.heads import DenseHead, spread_layers
from vg3s.vfm.pretrain.objectives import camera_token_tap, conf_regression

# a tiny pool: one scene, one key frame, small images (native 36 x 64 -> 28 x 56, patch multiple of 14)
TINY = ["--scenes", "1", "--frames", "1", "--native-size", "36", "64", "--image-size", "28", "56",
        "--batch-size", "1", "--log-every", "1", "--no-photometric", "--no-progress"]


def _history(out) -> list[dict]:
    return json.loads((out / "run.json").read_text())["history"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("pretrain-cache")


# --------------------------------------------------------------------------- data
def test_pretraining_scenes_are_disjoint_from_occupancy_splits():
    check_disjoint(PRETRAIN_SEED)
    for base in (0, 1, 7, 123456):
        assert PRETRAIN_SEED not in (scene_seed(base, "train"), scene_seed(base, "val"))
    with pytest.raises(ValueError, match="seed range"):
        check_disjoint(scene_seed(3, "val"))


def test_point_maps_land_on_the_rendered_voxels():
    """Points from z-depth, K and cam_to_ref, taken back to the world, lie on the voxel each pixel hits."""
    spec = PoolSpec(num_scenes=1, frames_per_scene=1, native_size=(36, 64), image_size=(36, 64))
    sample = render_sample(spec, 0)
    scene = generate_scene(spec.seed, 0, spec.pc_range, spec.voxel_size, spec.native_size, 1)
    pts = point_maps(sample["depth"][0], sample["intrinsic"][0], sample["cam_to_ref"][0])
    ref2world = scene.ego2world(0) @ scene.rig[0].cam2ego
    for c in range(6):
        view = render_view(scene, 0, c)
        hit = np.isfinite(view.depth)
        assert ((sample["depth"][0, c] > 0) == hit).all()
        world = pts[c][hit] @ ref2world[:3, :3].T + ref2world[:3, 3]
        offset = (world - scene.world.lower) / scene.world.voxel_size - (view.voxel[hit] + 0.5)
        assert np.abs(offset).max() <= 0.5 + 1e-3  # on the surface of the hit voxel
        assert (sample["labels"][0, c][~hit] == 17).all()


def test_resized_cropped_views_keep_their_geometry():
    """After resize + crop (36 x 64 -> 28 x 56: s = 0.875, 31 rows, the top 3 cropped) the intrinsic is the
    native one moved like the image (``u' = s u - left``, ``v' = s v - top``), and every output pixel's depth
    and label are those of the native pixel under its centre, so point maps stay on the rendered voxels."""
    spec = PoolSpec(num_scenes=1, frames_per_scene=1, native_size=(36, 64), image_size=(28, 56))
    sample = render_sample(spec, 0)
    scene = generate_scene(spec.seed, 0, spec.pc_range, spec.voxel_size, spec.native_size, 1)
    s, top = 0.875, 3
    rows = np.floor((np.arange(28) + 0.5 + top) / s).astype(int)
    cols = np.floor((np.arange(56) + 0.5) / s).astype(int)
    for c, rig in enumerate(scene.rig):
        k = rig.intrinsic
        want = np.array([[s * k[0, 0], 0, s * k[0, 2]], [0, s * k[1, 1], s * k[1, 2] - top], [0, 0, 1]])
        np.testing.assert_allclose(sample["intrinsic"][0, c], want, rtol=1e-6)
        view = render_view(scene, 0, c)
        np.testing.assert_array_equal(sample["labels"][0, c], view.labels[rows][:, cols])


def test_pose_encoding_of_the_reference_camera_is_identity():
    spec = PoolSpec(num_scenes=1, frames_per_scene=1, native_size=(36, 64), image_size=(28, 56))
    s = render_sample(spec, 0)
    pe = pose_encoding(s["cam_to_ref"][0], s["intrinsic"][0], spec.image_size)
    assert pe.shape == (6, 9)
    np.testing.assert_allclose(pe[0, :7], [0, 0, 0, 1, 0, 0, 0], atol=1e-6)
    k = s["intrinsic"][0, 3]  # the wider back camera has the larger horizontal FoV
    np.testing.assert_allclose(pe[3, 8], 2 * np.arctan(56 / (2 * k[0, 0])), rtol=1e-5)
    assert pe[3, 8] > pe[0, 8]
    # translation = where the reference camera sits in camera i's frame
    ext = np.linalg.inv(s["cam_to_ref"][0, 1])
    np.testing.assert_allclose(pe[1, :3], ext[:3, 3], atol=1e-5)


# --------------------------------------------------------------------------- losses / heads
def test_conf_regression_matches_the_formula_and_masks_invalid_pixels():
    pred = torch.zeros(1, 2, 2, 1)
    gt = torch.tensor([1.0, 2.0, 3.0, 100.0]).view(1, 2, 2, 1)
    conf = torch.full((1, 2, 2), 2.0, requires_grad=True)
    valid = torch.tensor([[[True, True], [True, False]]])
    reg, grad = conf_regression(pred, gt, conf, valid, alpha=0.2)
    expected = (2 * (1 + 2 + 3) - 3 * 0.2 * np.log(2.0)) / 3
    assert reg.item() == pytest.approx(expected, rel=1e-6)
    # pairs: rows (0,0)-(1,0): |(-3) - (-1)| = 2 ; columns (0,0)-(0,1): |(-2) - (-1)| = 1; each weighted by conf 2
    assert grad.item() == pytest.approx(2 * 2 + 2 * 1)
    (reg + grad).backward()
    assert conf.grad[0, 1, 1] == 0  # the invalid pixel gets no gradient


def test_spread_layers_ends_at_the_last_layer():
    assert spread_layers(24) == (5, 11, 17, 23)
    assert spread_layers(4) == (0, 1, 2, 3)
    assert spread_layers(2) == (0, 1)


def test_dense_head_and_camera_tap_shapes():
    vfm = loop.build_backbone("vggt", "tiny")
    tap = camera_token_tap(vfm.encoder)
    images = torch.rand(2, 1, 3, 3, 28, 56)
    tokens = vfm(images)
    cam = tap.pop(2, 1, 3)[:, 0]
    assert cam.shape == (2, 3, 2 * vfm.encoder.embed_dim)
    head = DenseHead(vfm.spec((28, 56)), out_channels=5)
    assert head(tokens).shape == (2, 3, 5, 28, 56)
    tap.remove()
    with pytest.raises(TypeError, match="--vfm vggt or dggt"):
        camera_token_tap(loop.build_backbone("dinov2", "tiny").encoder)


# --------------------------------------------------------------------------- CLI end to end
@pytest.mark.parametrize("family", ["vggt", "dinov2"])
def test_cli_trains_exports_and_the_loss_falls(tmp_path, cache, family):
    out, shipped = tmp_path / family, tmp_path / "weights"
    objective = "geometry" if family == "vggt" else "supervised-2d"
    argv = ["--vfm", family, "--objective", objective, "--steps", "8", "--lr", "3e-3", "--out", str(out),
            "--cache-dir", str(cache), *TINY, "--ship", "--weights-dir", str(shipped)]
    assert cli.main(argv) == 0
    hist = _history(out)
    assert len(hist) == 8
    first, last = np.mean([h["loss"] for h in hist[:2]]), np.mean([h["loss"] for h in hist[-2:]])
    assert last < 0.9 * first
    path = out / f"{family}-tiny-{objective}.safetensors"
    state = read_state_dict(path)
    prefix = "aggregator." if family == "vggt" else ""
    assert all(k.startswith(prefix) for k in state) and all(v.dtype == torch.bfloat16 for v in state.values())
    assert not any("head" in k for k in state)  # the pretraining heads are dropped
    # loads strictly through the VFM's own loader, and the weights are the trained ones
    from vg3s.vfm.dinov2 import build_dinov2
    from vg3s.vfm.vggt import build_vggt

    vfm = (build_vggt if family == "vggt" else build_dinov2)("tiny", weights=str(path), compute_dtype="float32")
    key = "patch_embed.patch_embed.proj.weight" if family == "vggt" else "patch_embed.proj.weight"
    torch.testing.assert_close(vfm.encoder.state_dict()[key], state[prefix + key].float())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fresh = loop.build_backbone(family, "tiny")
    assert not torch.equal(fresh.encoder.state_dict()[key], vfm.encoder.state_dict()[key])
    # --ship: copied beside a manifest entry that the demo-default resolver finds and hash-checks
    entry = W.entry(family, "tiny", weights_dir=shipped, objective=objective)
    assert entry["command"] == "python -m vg3s pretrain " + " ".join(argv)
    assert entry["steps"] == 8 and entry["seeds"]["scene_seed"] == PRETRAIN_SEED
    assert entry["generator_version"] == GENERATOR_VERSION
    assert entry["final_losses"]["loss"] == pytest.approx(hist[-1]["loss"], rel=1e-4)
    assert entry["labels_used"] is True and entry["control"] is (objective == "supervised-2d")
    # the supervised-2d control is never a family's demo default, only demo:supervised-2d reaches it
    want = None if entry["control"] else str(shipped / entry["file"])
    assert W.default_weights(family, "tiny", weights_dir=shipped) == want
    assert W.default_weights(family, "tiny", weights_dir=shipped, objective=objective) == str(shipped / entry["file"])
    assert W.sha256_of(shipped / entry["file"]) == W.sha256_of(path)


def test_resume_after_interrupt_matches_an_uninterrupted_run(tmp_path, cache, monkeypatch):
    args = ["--vfm", "dinov2", "--objective", "supervised-2d", "--steps", "4", "--ckpt-every", "1", "--cache-dir",
            str(cache), *TINY]
    straight = tmp_path / "straight"
    assert cli.main([*args, "--out", str(straight)]) == 0

    real = loop.make_batch
    monkeypatch.setattr(loop, "make_batch", interrupted(real, at_call=3))  # Ctrl-C at step 2
    resumed = tmp_path / "resumed"
    assert cli.main([*args, "--out", str(resumed)]) == 130
    assert torch.load(resumed / "checkpoint.pt", weights_only=True)["step"] == 2
    monkeypatch.setattr(loop, "make_batch", real)
    assert cli.main([*args, "--out", str(resumed), "--resume"]) == 0
    a = read_state_dict(straight / "dinov2-tiny-supervised-2d.safetensors")
    b = read_state_dict(resumed / "dinov2-tiny-supervised-2d.safetensors")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    assert [h["loss"] for h in _history(straight)] == pytest.approx([h["loss"] for h in _history(resumed)])
    assert [h["lr"] for h in _history(straight)] == [h["lr"] for h in _history(resumed)]  # the schedule resumed


def test_bad_input_gives_clear_errors(tmp_path, cache, capsys):
    assert cli.main(["--out", str(tmp_path / "x"), "--resume", "--cache-dir", str(cache), *TINY]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert cli.main(["--out", str(tmp_path / "y"), "--steps", "0", "--vfm", "resnet", *TINY]) == 2
    err = capsys.readouterr().err
    assert "--vfm must be one of" in err and "--steps must be >= 1" in err
    assert cli.main(["--out", str(tmp_path / "z"), "--scene-seed", "5", *TINY]) == 2
    assert "seed range" in capsys.readouterr().err
