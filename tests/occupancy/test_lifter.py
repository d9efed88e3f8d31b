"""Distribution-based lifter: inverse-CDF sampling, FPS subsets, pixel rays, pixel targets and loss, placement
(the FPS op itself: tests/ops/test_fps.py)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from vg3s.data.nuscenes import SURROUNDOCC_LABELS as LABELS
from vg3s.interfaces import ContractError, VoxelGrid
from vg3s.occupancy.anchors import AnchorSpace
from vg3s.occupancy.configs import DecoderConfig
from vg3s.occupancy.lifter import (
    GaussianLifter,
    inverse_cdf_sample,
    pixel_distribution_loss,
    pixel_distribution_target,
    pixel_rays,
)
from vg3s.occupancy.rig import surround_rig
from vg3s.ops import checks

GRID = VoxelGrid((-10.0, -10.0, -2.0, 10.0, 10.0, 2.0), 1.0)
IMAGE = (16, 32)


def test_inverse_cdf_one_hot_and_frequencies() -> None:
    one_hot = F.one_hot(torch.tensor([0, 3, 5]), 6).float()
    assert inverse_cdf_sample(one_hot).tolist() == [0, 3, 5]
    probs = torch.tensor([0.1, 0.0, 0.6, 0.3]).expand(20000, 4)
    idx = inverse_cdf_sample(probs, torch.Generator().manual_seed(0))
    freq = torch.bincount(idx, minlength=4).float() / 20000
    assert freq[1] == 0 and torch.allclose(freq, torch.tensor([0.1, 0.0, 0.6, 0.3]), atol=0.02)


def test_pixel_rays_project_back_to_pixel_centres() -> None:
    rig = surround_rig(1, 2, IMAGE)
    depths = torch.tensor([2.0, 7.5])
    pts = pixel_rays(rig, IMAGE, (4, 8), depths)  # [1, 2, 4, 8, 2, 3]
    cam = torch.einsum("bsij,bshwkj->bshwki", rig[:, :, :3, :3], pts) + rig[:, :, None, None, None, :3, 3]
    assert torch.allclose(cam[..., 2], depths.expand_as(cam[..., 2]), atol=1e-4)
    uv = cam[..., :2] / cam[..., 2:]
    assert torch.allclose(uv[0, 0, 0, 0, 0], torch.tensor([2.0, 2.0]), atol=1e-4)  # (0.5 / 8 * 32, 0.5 / 4 * 16)
    assert torch.allclose(uv[0, 1, 3, 7, 1], torch.tensor([30.0, 14.0]), atol=1e-4)


def test_singular_lidar2img_is_named() -> None:
    rig = surround_rig(1, 2, IMAGE)
    rig[0, 1] = 0.0
    with pytest.raises(ContractError, match=r"lidar2img is singular for \(sample, camera\) \[\[0, 1\]\]"):
        pixel_rays(rig, IMAGE, (2, 4), torch.tensor([1.0]))
    with checks.finite_checks(False):
        assert pixel_rays(rig, IMAGE, (2, 4), torch.tensor([1.0])).shape == (1, 2, 2, 4, 1, 3)


def test_pixel_target_marks_occupied_bins_and_empty_rays() -> None:
    rig = surround_rig(1, 1, IMAGE, height=0.5)  # camera at (0, 0, 0.5) looking along +x
    occ = torch.full((1, *GRID.shape), 17)
    occ[0, 15, 9:11, 2] = 4  # a wall slab at x in [5, 6), y in [-1, 1), z in [0, 1)
    occ[0, 17, :, :] = 0  # noise voxels never count
    depths = torch.linspace(1.0, 9.0, 17)  # 0.5 m steps
    target = pixel_distribution_target(occ, rig, GRID, IMAGE, (1, 1), depths, LABELS)
    assert target.shape == (1, 1, 1, 1, 18)
    hit = target[0, 0, 0, 0, :17].nonzero()[:, 0].tolist()
    assert [depths[i].item() for i in hit] == [5.0, 5.5] and not target[0, 0, 0, 0, 17]
    occ[0, 15] = 17
    assert pixel_distribution_target(occ, rig, GRID, IMAGE, (1, 1), depths, LABELS)[0, 0, 0, 0, 17]


def test_pixel_distribution_loss_is_bce_of_softmax() -> None:
    torch.manual_seed(0)
    rig = surround_rig(1, 2, IMAGE)
    occ = torch.randint(0, 18, (1, *GRID.shape))
    logits = torch.randn(1, 2, 2, 4, 9, requires_grad=True)
    loss = pixel_distribution_loss(logits, occ, rig, GRID, IMAGE, LABELS, (1.0, 9.0))
    target = pixel_distribution_target(occ, rig, GRID, IMAGE, (2, 4), torch.linspace(1.0, 9.0, 8), LABELS).float()
    p = logits.softmax(-1)
    want = -(target * p.log() + (1 - target) * (1 - p).log()).mean()
    assert torch.allclose(loss, want, atol=1e-6)
    loss.backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    with pytest.raises(ContractError, match="occupancy must be"):
        pixel_distribution_loss(logits, occ[:, :-1], rig, GRID, IMAGE, LABELS)


def _lifter(**overrides: object) -> GaussianLifter:
    fields = {"num_gaussians": 40, "num_random": 8, "dim": 4, "num_levels": 2, "depth_level": 0, "depth_bins": 8,
              "depth_range": [1.0, 8.0], "num_classes": 17, **overrides}
    cfg = DecoderConfig(**fields)
    return GaussianLifter(cfg, AnchorSpace(GRID.pc_range, tuple(cfg.scale_range)), GRID.pc_range)


def _force_bin(lifter: GaussianLifter, bin_index: int) -> None:
    with torch.no_grad():
        lifter.depth_head.proj.weight.zero_()
        lifter.depth_head.proj.bias.fill_(-50.0)
        lifter.depth_head.proj.bias[bin_index] = 50.0


def test_lifter_places_points_at_the_predicted_depth() -> None:
    torch.manual_seed(0)
    lifter = _lifter()
    _force_bin(lifter, 4)  # depth 5 m for every pixel
    rig = surround_rig(2, 2, IMAGE)
    levels = [torch.randn(2, 2, 4, 4, 8), torch.randn(2, 2, 4, 2, 4)]
    anchor, logits = lifter(levels, rig, IMAGE)
    assert anchor.shape == (2, 40, 28) and logits.shape == (2, 2, 4, 8, 9)
    means = lifter.space.means(anchor)
    cam_xy = means[:, :32, :2]  # distribution anchors first: 2 cams x 4 x 8 = 64 points FPS'd to 32
    depth = torch.maximum(cam_xy[..., 0].abs(), cam_xy[..., 1].abs())  # cameras look along +x and -x
    assert torch.allclose(depth, torch.full_like(depth, 5.0), atol=1e-3)
    assert torch.allclose(anchor[:, 32:], lifter.random_anchors[None].expand(2, -1, -1))


def test_lifter_drops_empty_and_out_of_range_pixels_and_falls_back() -> None:
    torch.manual_seed(0)
    rig = surround_rig(1, 2, IMAGE)
    levels = [torch.randn(1, 2, 4, 4, 8), torch.randn(1, 2, 4, 2, 4)]
    for bin_index in (8, 7):  # the "ray empty" bin; 8 m, which most pixels put outside z in [-2, 2)
        lifter = _lifter(depth_range=[1.0, 8.0] if bin_index == 8 else [20.0, 30.0])
        _force_bin(lifter, bin_index)
        means = lifter.space.means(lifter(levels, rig, IMAGE)[0][:, :32])
        lo, hi = torch.tensor(GRID.pc_range[:3]), torch.tensor(GRID.pc_range[3:])
        assert ((means >= lo) & (means <= hi)).all()
        assert means[..., 0].std() > 2.0  # uniform fallback spread over the range, not the rays


def test_lifter_pads_too_few_points_with_jitter() -> None:
    torch.manual_seed(0)
    lifter = _lifter(num_gaussians=200, num_random=8)  # 64 pixels < 192 anchors
    _force_bin(lifter, 2)
    rig = surround_rig(1, 2, IMAGE)
    levels = [torch.randn(1, 2, 4, 4, 8), torch.randn(1, 2, 4, 2, 4)]
    means = lifter.space.means(lifter(levels, rig, IMAGE)[0][0, :192])
    depth = torch.maximum(means[:, 0].abs(), means[:, 1].abs())
    assert (depth - 3.0).abs().max() < 1.0 and (depth - 3.0).abs().max() > 1e-3  # 3 m +- jitter
    assert torch.unique(means, dim=0).shape[0] == 192


def test_fps_subsets_give_the_requested_count() -> None:
    torch.manual_seed(0)
    lifter = _lifter(fps_subsets=3)
    _force_bin(lifter, 4)
    anchor, _ = lifter([torch.randn(1, 2, 4, 4, 8), torch.randn(1, 2, 4, 2, 4)], surround_rig(1, 2, IMAGE), IMAGE)
    assert anchor.shape == (1, 40, 28) and torch.unique(anchor[0, :32], dim=0).shape[0] == 32
