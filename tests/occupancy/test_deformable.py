"""View-guided deformable aggregation: key points, projection masks, masked softmax, the module (the sampling op
itself: tests/ops/test_deform.py)."""

from __future__ import annotations

import math

import torch

from vg3s.occupancy.deformable import (
    DeformableAggregation,
    KeyPointGenerator,
    project_points,
    segment_softmax,
)
from vg3s.occupancy.rig import surround_rig


def test_fixed_key_points_scaled_rotated_by_rt_and_centred() -> None:
    gen = KeyPointGenerator(dim=8, num_learnable=0)
    means = torch.tensor([[[1.0, 2.0, 3.0]]])
    scales = torch.tensor([[[2.0, 1.0, 0.5]]])
    # 90 degrees about z: R maps e_x -> e_y, so R^T maps e_x -> -e_y and e_y -> e_x
    q = torch.tensor([[[math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]]])
    pts = gen(means, scales, q, torch.zeros(1, 1, 8))[0, 0]
    assert pts.shape == (7, 3)
    # reference order centre, +x, -x, +y, -y, +z, -z of offsets 0.45 * scale, then R^T
    want = torch.tensor([[0, 0, 0], [0, -0.9, 0], [0, 0.9, 0], [0.45, 0, 0],
                         [-0.45, 0, 0], [0, 0, 0.225], [0, 0, -0.225]]) + means[0, 0]
    assert torch.allclose(pts, want, atol=1e-6)


def test_learned_key_points_are_bounded_by_scale() -> None:
    torch.manual_seed(0)
    gen = KeyPointGenerator(dim=8, num_learnable=6, learnable_scale=6.0)
    torch.nn.init.normal_(gen.learnable_fc.weight, std=10.0)
    pts = gen(torch.zeros(1, 5, 3), torch.full((1, 5, 3), 0.5), torch.tensor([1.0, 0, 0, 0]).expand(1, 5, 4),
              torch.randn(1, 5, 8))
    assert pts.shape == (1, 5, 13, 3)
    assert pts[:, :, 7:].abs().max() <= 0.5 * 3.0 + 1e-6  # (sigmoid - 0.5) * 6 * scale


def test_projection_validity() -> None:
    rig = surround_rig(1, 1, (20, 40))  # one camera at z = 1.5 m looking along +x
    pts = torch.tensor([[[[10.0, 0.0, 1.5], [-10.0, 0.0, 1.5], [10.0, 100.0, 1.5], [1e-6, 0.0, 1.5]]]])
    uv, valid = project_points(pts, rig, (20, 40))
    assert uv.shape == (1, 1, 1, 4, 2) and valid.shape == (1, 1, 1, 4)
    assert torch.allclose(uv[0, 0, 0, 0], torch.tensor([0.5, 0.5]))  # on the optical axis -> image centre
    assert valid[0, 0, 0].tolist() == [True, False, False, False]  # behind, outside, too close


def _dense_masked_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Reference formulation on [A, S, L, P, G]: -inf where invalid, softmax over (S, L, P), all-invalid -> 0."""
    a, s, l, p, g = logits.shape
    x = logits.masked_fill(~mask, float("-inf")).reshape(a, s * l * p, g)
    miss = (~mask).reshape(a, -1, g).all(1, keepdim=True)
    x = x.masked_fill(miss, 0.0)
    return (x.softmax(1) * ~miss).view(a, s, l, p, g)


def test_segment_softmax_equals_dense_masked_softmax() -> None:
    torch.manual_seed(0)
    a, s, l, p, g = 5, 3, 2, 4, 2
    logits = torch.randn(a, s, l, p, g)
    valid = torch.rand(a, s, p) < 0.4
    valid[0] = False  # a Gaussian seen by no camera
    keep = torch.rand(a, s, l, p, g) > 0.2  # attention dropout
    ai, si, pi = valid.nonzero(as_tuple=True)
    pair_logits = logits[ai, si, :, pi]  # [n, L, G]
    w = segment_softmax(pair_logits, keep[ai, si, :, pi], ai, a)
    dense = _dense_masked_softmax(logits, valid[:, :, None, :, None] & keep)
    assert torch.allclose(w, dense[ai, si, :, pi], atol=1e-6)
    sums = torch.zeros(a, g).index_add_(0, ai, w.sum(1))
    assert torch.allclose(sums[1:][sums[1:] > 0], torch.ones(1)) and torch.equal(sums[0], torch.zeros(g))


def test_module_unseen_gaussian_gets_only_the_output_bias() -> None:
    torch.manual_seed(0)
    mod = DeformableAggregation(dim=8, num_groups=2, num_levels=2, num_learnable=2, attn_drop=0.0).eval()
    image = (16, 32)
    rig = surround_rig(1, 2, image)
    levels = [torch.randn(1, 2, 8, 4, 8), torch.randn(1, 2, 8, 2, 4)]
    means = torch.tensor([[[10.0, 0.0, 1.0], [0.0, 0.0, 200.0]]])  # the second is straight above every camera
    scales = torch.full((1, 2, 3), 0.5)
    rot = torch.tensor([1.0, 0, 0, 0]).expand(1, 2, 4)
    feat = torch.randn(1, 2, 8)
    out = mod(feat, torch.zeros(1, 2, 8), means, scales, rot, levels, rig, image)
    assert torch.allclose(out[0, 1], mod.output_proj.bias)
    assert not torch.allclose(out[0, 0], mod.output_proj.bias)


def test_module_gradients_reach_features_and_key_point_offsets() -> None:
    torch.manual_seed(0)
    mod = DeformableAggregation(dim=8, num_groups=2, num_levels=1, num_learnable=2, attn_drop=0.15).train()
    torch.nn.init.normal_(mod.weights_fc.weight)
    image = (16, 32)
    rig = surround_rig(1, 2, image)
    level = torch.randn(1, 2, 8, 4, 8, requires_grad=True)
    means = torch.tensor([[[8.0, 1.0, 1.0], [-6.0, -1.0, 1.5]]], requires_grad=True)
    out = mod(torch.randn(1, 2, 8), torch.zeros(1, 2, 8), means, torch.full((1, 2, 3), 0.5),
              torch.tensor([1.0, 0, 0, 0]).expand(1, 2, 4), [level], rig, image)
    out.square().sum().backward()
    for t in (level.grad, means.grad, mod.keypoints.learnable_fc.weight.grad, mod.camera_encoder[0].weight.grad):
        assert t is not None and torch.isfinite(t).all() and t.abs().sum() > 0
