"""Self-supervised DINOv2 / DINOv3 objectives, DVGT's ego geometry, the deep variants and resume refusals."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from vfm_helpers import interrupted

from vg3s.data.render import render_view
from vg3s.data.world import generate_scene
from vg3s.vfm.pretrain import cli, loop
from vg3s.vfm.pretrain.data import PoolSpec, render_sample, temporal_targets
from vg3s.vfm.pretrain.recipe import DINOV2_RECIPE, DINOV3_RECIPE
from vg3s.vfm.pretrain.ssl import (
    DINOv2Objective,
    DINOv3Objective,
    dino_loss,
    gram_loss,
    koleo,
    sinkhorn_knopp,
    vit_tokens,
)
from vg3s.vfm.pretrain.views import block_masks

# one scene, two key frames, images a multiple of both patch sizes' crops (32 x 64 for patch 16, 28 x 56 for 14);
# one thread: two OpenMP threads on a shared 2-core machine are several times slower
POOL = ["--scenes", "1", "--frames", "2", "--native-size", "36", "64", "--batch-size", "1", "--log-every", "1",
        "--no-photometric", "--no-progress", "--threads", "1"]
SMALL = [*POOL, "--image-size", "32", "64"]
SMALL14 = [*POOL, "--image-size", "28", "56"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("ssl-cache")


@pytest.fixture(autouse=True)
def _restore_threads():
    """``--threads 1`` of the CLI runs sets torch's global thread count; later tests get theirs back."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def _backbone(family: str, variant: str = "tiny"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return loop.build_backbone(family, variant)


# --------------------------------------------------------------------------- deep variants
@pytest.mark.parametrize("family", ["vggt", "dggt", "dvgt", "dinov2", "dinov3"])
def test_deep_variants_have_twelve_layers_and_every_k_divides_them(family):
    vfm = _backbone(family, "deep")
    assert vfm.num_layers == 12 and all(12 % k == 0 for k in (1, 2, 3, 4, 6, 12))
    assert vfm.token_dims[0] == {"vggt": 128, "dggt": 128, "dvgt": 192, "dinov2": 64, "dinov3": 64}[family]


# --------------------------------------------------------------------------- the SSL pieces
def test_koleo_matches_the_nearest_neighbour_formula():
    x = torch.tensor([[1.0, 0.0], [0.8, 0.6], [0.0, 1.0], [-1.0, 0.0]])
    # neighbours by cosine: 0 -> 1, 1 -> 0 (0.8 > 0.6), 2 -> 1, 3 -> 2 (0 vs -0.8 vs -1: index 2)
    d = [np.linalg.norm(x[i] - x[j]) for i, j in ((0, 1), (1, 0), (2, 1), (3, 2))]
    assert koleo(x).item() == pytest.approx(-np.mean(np.log(np.array(d) + 1e-8)), rel=1e-5)


def test_sinkhorn_is_the_official_iteration_and_balances_the_prototypes():
    logits = torch.randn(64, 16, dtype=torch.float64) * 0.2
    q = torch.exp(logits / 0.07).T  # the official order of operations, in float64
    q = q / q.sum()
    for _ in range(3):
        q = q / q.sum(1, keepdim=True) / 16
        q = q / q.sum(0, keepdim=True) / 64
    torch.testing.assert_close(sinkhorn_knopp(logits, 0.07), (q * 64).T.float(), rtol=1e-4, atol=1e-6)
    # finite for logits spanning hundreds of temperatures (the log domain), every sample's row summing to 1
    wide = sinkhorn_knopp(torch.randn(64, 16) * 30, 0.07)
    torch.testing.assert_close(wide.sum(1), torch.ones(64), rtol=0, atol=1e-4)
    # iterated to convergence every prototype holds M / K of the mass
    torch.testing.assert_close(sinkhorn_knopp(logits, 0.07, iters=200).sum(0), torch.full((16,), 4.0),
                               rtol=1e-3, atol=0.0, check_dtype=False)


def test_dino_loss_pairs_each_crop_with_the_other_views_only():
    k = 5
    s = [torch.randn(3, k) for _ in range(4)]  # 2 global + 2 local student crops
    t = [F.softmax(torch.randn(3, k), -1) for _ in range(2)]

    def ce(p, z):
        return -(p * F.log_softmax(z / 0.1, -1)).sum(-1).mean()

    pairs = [(0, 1), (1, 0), (2, 0), (2, 1), (3, 0), (3, 1)]  # (student crop, teacher crop): 2 n_l + 2 = 6
    want = sum(ce(t[g], s[i]) for i, g in pairs) / len(pairs)
    torch.testing.assert_close(dino_loss(s, t, 0.1), want)


def test_gram_loss_is_zero_for_equal_directions_and_positive_otherwise():
    a = torch.randn(2, 9, 8)
    assert gram_loss(a, 3 * a).item() == pytest.approx(0.0, abs=1e-6)
    assert gram_loss(a, torch.randn(2, 9, 8)).item() > 0.01


@pytest.mark.parametrize("recipe", [DINOV2_RECIPE, DINOV3_RECIPE], ids=["dinov2", "dinov3"])
def test_block_masks_follow_the_stratified_ratios(recipe):
    rng = np.random.default_rng(0)
    m = block_masks(12, 8, rng, recipe)
    assert m.shape == (12, 64) and m.dtype == torch.bool
    counts = sorted(m.sum(1).tolist())
    assert counts[:6] == [0] * 6 and all(c > 0 for c in counts[6:])  # half the crops carry a mask
    assert max(counts) <= 0.5 * 64
    if recipe.mask_upper_edge:  # DINOv3: exactly int(N * upper edge) cells
        assert counts[6:] == sorted(int(64 * e) for e in np.linspace(0.1, 0.5, 7)[1:])


def test_the_mask_token_replaces_only_masked_patch_embeddings():
    enc = _backbone("dinov2").encoder
    x = torch.randn(2, 3, 28, 28)
    masks = torch.zeros(2, 4, dtype=torch.bool)
    masks[0, 1] = True
    t0, _ = enc.prepare_tokens(x)
    t1, _ = enc.prepare_tokens(x, masks)
    changed = (t0 - t1).abs().sum(-1) > 0  # [2, 1 + 4 registers + 4 patches]
    assert changed.nonzero().tolist() == [[0, enc.num_prefix + 1]]


class _RecordingBatch(dict):
    """A batch that records which entries were read."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.read: set[str] = set()

    def __getitem__(self, key):
        self.read.add(key)
        return super().__getitem__(key)


@pytest.mark.parametrize("family", ["dinov2", "dinov3"])
def test_ssl_batches_carry_no_labels_and_the_objective_reads_only_images(family, cache):
    """The loop builds an SSL batch with the images only; given a full labelled batch, the objective reads nothing
    but the images -- no depth, points, cameras or classes can reach the loss."""
    vfm = _backbone(family)
    obj = (DINOv2Objective if family == "dinov2" else DINOv3Objective)(vfm, (32, 64))
    assert obj.labels_used is False and obj.batch_keys == ("images",)
    spec = PoolSpec(num_scenes=1, frames_per_scene=1, native_size=(36, 64), image_size=(32, 64))
    from vg3s.vfm.pretrain.data import ensure_pool, load_pool

    pool = load_pool(ensure_pool(spec, cache, show_progress=False), spec)
    batch = loop.make_batch(pool, np.array([0]), spec.image_size, None, obj.batch_keys)
    assert set(batch) == {"images"}
    full = _RecordingBatch(loop.make_batch(pool, np.array([0]), spec.image_size, None))
    assert {"labels", "depth", "points", "pose"} <= set(full)
    obj.begin_step(0, 10, seed=0)
    out = obj(vfm, full)
    assert full.read == {"images"} and torch.isfinite(out["loss"])


def test_ema_teacher_moves_towards_the_student_with_the_momentum():
    vfm = _backbone("dinov2")
    obj = DINOv2Objective(vfm, (32, 64))
    t = next(obj.teacher["backbone"].parameters())
    s = next(vfm.encoder.parameters())
    torch.testing.assert_close(t, s)  # the teacher starts as a copy
    with torch.no_grad():
        s.add_(1.0)
    before = t.clone()
    obj.after_update(vfm, step=0, total=10)  # cosine momentum at step 0: 0.992
    torch.testing.assert_close(t, 0.992 * before + 0.008 * s)
    assert all(not p.requires_grad for p in obj.teacher.parameters())


def test_gram_teacher_is_a_snapshot_of_the_ema_teacher_from_gram_start():
    vfm = _backbone("dinov3")
    obj = DINOv3Objective(vfm, (32, 64))
    with torch.no_grad():
        next(obj.teacher["backbone"].parameters()).add_(1.0)
    obj.begin_step(4, 10, seed=0)
    assert not bool(obj.gram_ready)
    obj.begin_step(5, 10, seed=0)  # gram_start 0.5
    assert bool(obj.gram_ready)
    torch.testing.assert_close(next(obj.gram_teacher.parameters()), next(obj.teacher["backbone"].parameters()))
    cls, patches = vit_tokens(obj.gram_teacher, torch.randn(1, 3, 32, 32))
    assert cls.shape == (1, 64) and patches.shape == (1, 4, 64)


@pytest.mark.parametrize("family", ["dinov2", "dinov3"])
def test_ssl_loss_falls_on_a_fixed_batch(family, cache, tmp_path):
    """A few steps of the SSL objective through the CLI: the total loss falls and the teacher has not collapsed."""
    out = tmp_path / family
    argv = ["--vfm", family, "--steps", "8", "--lr", "2e-3", "--out", str(out), "--cache-dir", str(cache),
            *(SMALL if family == "dinov3" else SMALL14)]
    assert cli.main(argv) == 0
    run = json.loads((out / "run.json").read_text())
    hist = run["history"]
    assert run["labels_used"] is False and run["config"]["objective"] == f"{family}-ssl"
    first, last = np.mean([h["loss"] for h in hist[:3]]), np.mean([h["loss"] for h in hist[-3:]])
    assert last < first
    assert hist[-1]["teacher_entropy"] > 0.5 * math.log(DINOV2_RECIPE.prototypes)


# --------------------------------------------------------------------------- DVGT ego geometry
def test_ego_points_of_the_last_frame_land_on_its_voxels_through_the_first_frame():
    """The window's last-frame pixels in the first frame's ego frame, taken to the world with that frame's ego pose,
    lie on the voxels they hit; the first ego pose is the identity and the second is the ego motion."""
    spec = PoolSpec(num_scenes=1, frames_per_scene=2, native_size=(36, 64), image_size=(36, 64))
    s = render_sample(spec, 0)
    scene = generate_scene(spec.seed, 0, spec.pc_range, spec.voxel_size, spec.native_size, 2)
    points, ego = temporal_targets(s["depth"][1:], s["intrinsic"][1:], s["cam_to_ego"][1:], s["ego_to_first"][None])
    np.testing.assert_allclose(ego[0, 0], [0, 0, 0, 1, 0, 0, 0], atol=1e-6)
    motion = np.linalg.inv(scene.ego2world(0)) @ scene.ego2world(1)
    np.testing.assert_allclose(ego[0, 1, :3], motion[:3, 3], atol=1e-4)
    first2world = scene.ego2world(0)
    for c in range(6):
        view = render_view(scene, 1, c)
        hit = np.isfinite(view.depth)
        world = points[0, c][hit] @ first2world[:3, :3].T + first2world[:3, 3]
        offset = (world - scene.world.lower) / scene.world.voxel_size - (view.voxel[hit] + 0.5)
        assert np.abs(offset).max() <= 0.5 + 1e-3


def test_dvgt_ego_geometry_trains_the_cross_frame_attention(tmp_path, cache):
    out = tmp_path / "dvgt"
    argv = ["--vfm", "dvgt", "--steps", "6", "--lr", "3e-3", "--ckpt-every", "3", "--out", str(out), "--cache-dir",
            str(cache), *SMALL]
    assert cli.main(argv) == 0
    hist = json.loads((out / "run.json").read_text())["history"]
    assert np.mean([h["loss"] for h in hist[-2:]]) < np.mean([h["loss"] for h in hist[:2]])
    state = torch.load(out / "checkpoint.pt", weights_only=True)["model"]
    fresh = _backbone("dvgt").encoder.state_dict()
    key = "cross_frame_blocks.0.attn.qkv.weight"
    assert not torch.equal(state["vfm.encoder." + key], fresh[key])  # got a gradient (2 frames attend)
    assert cli.main([*argv[:-len(SMALL)], *SMALL, "--window", "3"]) == 2  # 3 frames > the pool's 2 per scene


def test_resume_with_other_settings_is_refused_naming_each(tmp_path, cache, capsys):
    out = tmp_path / "r"
    base = ["--vfm", "dinov2", "--objective", "supervised-2d", "--steps", "2", "--out", str(out), "--cache-dir",
            str(cache), *SMALL14]
    assert cli.main(base) == 0
    capsys.readouterr()
    assert cli.main([*base, "--resume", "--lr", "5e-4", "--seed", "3", "--log-every", "2"]) == 2
    err = capsys.readouterr().err
    assert "lr (checkpoint 0.001, now 0.0005)" in err and "seed (checkpoint 0, now 3)" in err
    assert "log_every" not in err  # run-directory settings may change between pieces


# --------------------------------------------------------------------------- linear probes
def test_patch_targets_and_probes_recover_a_linear_signal():
    from vg3s.vfm.pretrain.probes import depth_probe, patch_targets, semantic_probe

    depth = np.zeros((1, 1, 4, 4), np.float32)
    depth[0, 0, :2, :2] = [[2, 4], [0, 6]]  # 3 of 4 pixels hit: valid, mean 4
    depth[0, 0, :2, 2:] = [[0, 0], [0, 5]]  # 1 of 4: invalid
    labels = np.full((1, 1, 4, 4), 17, np.uint8)
    labels[0, 0, 2:, :2] = [[3, 3], [3, 5]]
    log_d, valid, label = patch_targets(depth, labels, patch=2)
    assert valid[0, 0].tolist() == [True, False, False, False]
    assert log_d[0, 0, 0] == pytest.approx(math.log(4.0)) and label[0, 0].tolist() == [17, 17, 3, 17]
    # features that carry the targets linearly are probed near-perfectly, noise is not
    g = torch.Generator().manual_seed(0)
    y = torch.rand(400, generator=g) * 3
    x = torch.cat([y[:, None], torch.randn(400, 7, generator=g)], 1)
    good = depth_probe(x[:300], y[:300], x[300:], y[300:])
    bad = depth_probe(torch.randn(400, 8, generator=g)[:300], y[:300], torch.randn(100, 8, generator=g), y[300:])
    assert good["depth_absrel"] < 0.01 < 0.2 < bad["depth_absrel"]
    cls = torch.randint(0, 3, (400,), generator=g)
    xc = torch.nn.functional.one_hot(cls, 3).float() + 0.1 * torch.randn(400, 3, generator=g)
    sem = semantic_probe(xc[:300], cls[:300], xc[300:], cls[300:], num_classes=3)
    assert sem["sem_acc"] == 1.0 and sem["sem_miou"] == 1.0


@pytest.mark.slow
def test_probe_cli_prints_a_row_per_weights_and_a_random_control(capsys, cache):
    from vg3s.vfm.pretrain import probes

    assert probes.main(["--variant", "tiny", "--families", "vggt,dinov2", "--scenes", "9", "--cache-dir",
                        str(cache), "--threads", "1"]) == 0
    table = capsys.readouterr().out
    assert table.count("random init") == 2 and "vggt-tiny-geometry.safetensors" in table
    assert "dinov2-tiny-supervised-2d.safetensors | supervised-2d | yes" in table


def test_ssl_resume_matches_an_uninterrupted_run(tmp_path, cache, monkeypatch):
    """The EMA teacher, the centres and the Gram teacher (taken at step 2 of 4) are part of the checkpoint and every
    crop / mask is drawn from (seed, step): an interrupted DINOv3 run resumes exactly."""
    from vg3s.vfm.loading import read_state_dict

    args = ["--vfm", "dinov3", "--steps", "4", "--ckpt-every", "1", "--cache-dir", str(cache), *SMALL]
    assert cli.main([*args, "--out", str(tmp_path / "straight")]) == 0
    real = loop.make_batch
    monkeypatch.setattr(loop, "make_batch", interrupted(real, at_call=4))  # Ctrl-C at step 3
    assert cli.main([*args, "--out", str(tmp_path / "resumed")]) == 130
    monkeypatch.setattr(loop, "make_batch", real)
    assert cli.main([*args, "--out", str(tmp_path / "resumed"), "--resume"]) == 0
    a = read_state_dict(tmp_path / "straight" / "dinov3-tiny-dinov3-ssl.safetensors")
    b = read_state_dict(tmp_path / "resumed" / "dinov3-tiny-dinov3-ssl.safetensors")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    hist = [json.loads((tmp_path / d / "run.json").read_text())["history"] for d in ("straight", "resumed")]
    assert [h["gram"] for h in hist[0]] == pytest.approx([h["gram"] for h in hist[1]])
    assert hist[0][-1]["gram"] > 0  # the Gram phase ran
