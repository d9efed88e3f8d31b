"""The sparse conv encoder: voxelization and the encoder's invariances (the convolution op itself:
tests/ops/test_spconv.py)."""

from __future__ import annotations

import torch

from vg3s.occupancy.sparse_conv import SparseConvEncoder, voxelize


def test_voxelize_clamps_and_pools_duplicates_by_mean() -> None:
    pts = torch.tensor([[[0.2, 0.2, 0.2], [0.7, 0.9, 0.1], [5.0, 1.5, -3.0], [1.5, 1.5, 0.5]]])
    vox = voxelize(pts, (0.0, 0.0, 0.0), 1.0, (2, 2, 2))
    assert vox.coords.tolist() == [[0, 0, 0, 0], [0, 1, 1, 0]]  # the outside point is clamped to (1, 1, 0)
    assert vox.inverse.tolist() == [0, 0, 1, 1]
    pooled = vox.pool(torch.tensor([[1.0], [3.0], [10.0], [20.0]]))
    assert pooled[:, 0].tolist() == [2.0, 15.0]


def test_encoder_is_invariant_to_gaussian_order_and_shares_voxel_outputs() -> None:
    torch.manual_seed(0)
    enc = SparseConvEncoder(8, (-4.0, -4.0, -2.0, 4.0, 4.0, 2.0), 1.0, kernel_size=3, layers=2)
    means = torch.rand(1, 30, 3) * torch.tensor([8.0, 8.0, 4.0]) - torch.tensor([4.0, 4.0, 2.0])
    means[0, 1] = means[0, 0] + 0.01  # same voxel as Gaussian 0
    feat = torch.randn(1, 30, 8)
    out = enc(feat, means)
    perm = torch.randperm(30)
    assert torch.allclose(enc(feat[:, perm], means[:, perm]), out[:, perm], atol=1e-6)
    assert torch.allclose(out[0, 0], out[0, 1])
