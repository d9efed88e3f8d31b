"""The five frozen VFM families: shapes against the paper, official sizes, frozen behaviour, errors, bf16."""

from __future__ import annotations

import pytest
import torch
from vfm_helpers import FAMILIES, build, images_for

from vg3s.interfaces import VFM, ContractError
from vg3s.ops.checks import finite_checks
from vg3s.vfm import dinov2, dinov3, dvgt, vggt
from vg3s.vfm.loading import RandomInitWarning

SIZES = {  # small variants: (width d, depth N)
    "vggt": (128, 12), "dggt": (128, 12), "dvgt": (128, 12), "dinov2": (128, 12), "dinov3": (128, 12),
}


@pytest.mark.parametrize("variant", ["tiny", "small"])
def test_token_shapes_follow_the_paper(family, variant):
    """L = h * w patch tokens per layer, D_V = |B| * d, N = depth, stride = patch size."""
    vfm = build(family, variant)
    assert isinstance(vfm, VFM)
    d = vfm.encoder.embed_dim
    grid = (2, 3)
    x = images_for(family, t=2, s=2, grid=grid)
    tokens = vfm(x)
    assert len(tokens.layers) == vfm.num_layers == (4 if variant == "tiny" else SIZES[family.name][1])
    for layer in tokens.layers:
        assert layer.shape == (1, 2, grid[0] * grid[1], family.kinds * d)
        assert layer.dtype == torch.float32 and torch.isfinite(layer).all()
    assert tokens.grids == [grid] * vfm.num_layers and tokens.strides == [family.patch] * vfm.num_layers
    assert tokens.spec == vfm.spec(x.shape[-2:])
    assert vfm.token_dims == (family.kinds * d,) * vfm.num_layers


@pytest.mark.parametrize(("make", "keys", "params"), [
    (vggt.vggt_1b, 1210, 909_112_320),  # VGGT-1B aggregator (reference: 1210 keys, 909.1M)
    (dvgt.dvgt_1, 1667, 1_210_307_584),
    (dinov2.dinov2_vitl14_reg, 344, 304_372_736),  # reference: 344 keys, 304.37M
    (dinov3.dinov3_vitl16, 368, 303_154_176),  # reference: 368 keys, 303.2M
    (dinov3.dinov3_vits16, 188, 21_601_152),  # reference: 21.6M
])
def test_official_sizes_have_the_official_key_count_and_parameters(make, keys, params):
    with torch.device("meta"):  # no memory, no init cost
        vfm = make()
    assert len(vfm.encoder.state_dict()) == keys
    assert sum(p.numel() for p in vfm.parameters()) == params


def test_official_variants_default_layer_layout():
    with torch.device("meta"):
        for name, d_v in (("vggt", 2048), ("dggt", 2048), ("dvgt", 3072), ("dinov2", 1024), ("dinov3", 1024)):
            fam = FAMILIES[name]
            vfm = fam.variants[fam.official]()
            assert vfm.num_layers == 24 and vfm.token_dims == (d_v,) * 24
    assert vfm.preferred_image_size((900, 1600)) == (288, 512)  # DINOv3 / DVGT width 512


def test_frozen_means_eval_no_grad_and_bf16_weights(family):
    vfm = build(family, "tiny", compute_dtype="bfloat16")
    vfm.train()
    assert not vfm.training and not any(m.training for m in vfm.modules())
    assert not any(p.requires_grad for p in vfm.parameters())
    out = vfm(images_for(family))
    assert all(x.grad_fn is None and not x.requires_grad for x in out.layers)
    convs = [m for m in vfm.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    assert all(m.weight.dtype == torch.bfloat16 for m in convs)  # matmul weights cast once
    norms = [m for m in vfm.modules() if isinstance(m, torch.nn.LayerNorm)]
    assert all(m.weight.dtype == torch.float32 for m in norms)


def test_unfrozen_trains_in_float32(family):
    vfm = build(family, "tiny", frozen=False, compute_dtype="float32")
    vfm.train()
    assert vfm.training and all(p.requires_grad for p in vfm.parameters())
    sum(x.square().mean() for x in vfm(images_for(family)).layers).backward()
    grads = [p.grad for n, p in vfm.named_parameters() if "blocks.0." in n]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)


def test_wrong_image_size_names_the_size_to_use(family):
    vfm = build(family, "tiny")
    p = family.patch
    with pytest.raises(ContractError, match=f"resize or crop to {2 * p}x{4 * p}"):
        vfm(torch.rand(1, 1, 2, 3, 2 * p + 3, 4 * p - 2))


def test_nan_images_are_rejected(family):
    vfm = build(family, "tiny")
    x = images_for(family)
    x[0, 0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ContractError, match="the image batch has 1 NaN/inf"):
        vfm(x)
    with finite_checks(False):  # an unchecked training step: no host synchronisation, the NaN goes through
        assert not torch.isfinite(vfm(x).layers[-1]).all()


def test_unknown_variant_lists_choices(family):
    with pytest.raises(ValueError, match="Choose vfm.variant from: tiny, deep, small"):
        family.build(variant="tinyy")


def test_random_init_warns_loudly(family, caplog):
    with pytest.warns(RandomInitWarning, match="RANDOMLY INITIALISED"):
        family.build(variant="tiny")
    assert "RANDOMLY INITIALISED" in caplog.text and "vfm.weights" in caplog.text


def test_bf16_stays_close_to_fp32(family):
    """Measured (random weights): relative L2 error ~0.3 % per layer for every family, tiny or small."""
    ref = build(family, "tiny", compute_dtype="float32")
    fast = build(family, "tiny", compute_dtype="bfloat16")
    fast.encoder.load_state_dict(ref.encoder.state_dict())
    x = images_for(family, t=2, s=3, grid=(3, 4))
    for a, b in zip(ref(x).layers, fast(x).layers):
        assert ((a - b).norm() / a.norm()).item() < 0.01


def test_attention_mixes_views_and_frames_as_the_family_does(family):
    """Global / cross-view attention mixes cameras; only DVGT looks at past frames; DINO sees one image."""
    vfm = build(family, "tiny", compute_dtype="float32")
    x = images_for(family, t=2, s=2)
    base = vfm(x).layers[-1]
    other_view = x.clone()
    other_view[:, -1, 1] = torch.rand_like(other_view[:, -1, 1])
    past = x.clone()
    past[:, 0] = torch.rand_like(past[:, 0])
    view0_changed = not torch.allclose(vfm(other_view).layers[-1][:, 0], base[:, 0])
    past_changed = not torch.allclose(vfm(past).layers[-1], base)
    assert view0_changed == (family.kinds > 1)
    assert past_changed == (family.name == "dvgt")


def test_vggt_reference_view_has_its_own_tokens():
    """Camera 0 gets slot 0 of the camera / register tokens, the others slot 1 (VGGT's reference frame)."""
    vfm = build(FAMILIES["vggt"], "tiny", compute_dtype="float32")
    x = images_for(FAMILIES["vggt"], s=1).expand(1, 1, 3, -1, -1, -1).contiguous()  # three identical views
    out = vfm(x).layers[0]  # frame-attention half only depends on the image and its special tokens
    d = vfm.encoder.embed_dim
    assert torch.allclose(out[:, 1, :, :d], out[:, 2, :, :d])
    assert not torch.allclose(out[:, 0, :, :d], out[:, 1, :, :d])


def test_dvgt_frame_limit():
    vfm = build(FAMILIES["dvgt"], "tiny")
    with pytest.raises(ContractError, match="at most 48 frames"):
        vfm(images_for(FAMILIES["dvgt"], t=49, s=1, grid=(1, 1)))


def test_imagenet_normalisation_happens_inside_the_vfm():
    """Images in [0, 1] are normalised with the ImageNet mean / std before the backbone, as officially."""
    vfm = build(FAMILIES["dinov2"], "tiny", compute_dtype="float32")
    x = images_for(FAMILIES["dinov2"], t=2, s=2)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
    want = vfm.encoder.intermediate_layers(((x[:, -1] - mean) / std).flatten(0, 1))
    for a, b in zip(vfm(x).layers, want):
        torch.testing.assert_close(a.flatten(0, 1), b)
    assert "pixel_mean" not in vfm.state_dict()  # non-persistent: the state dict stays the official one
