"""Pure-PyTorch sub-manifold sparse conv: equals a dense Conv3d on the mean-voxelized features."""

from __future__ import annotations

import torch

from vg3s.occupancy.sparse_conv import SparseConvEncoder, SubMConv3d, build_rulebook, voxelize


def _dense_reference(conv: SubMConv3d, coords: torch.Tensor, feats: torch.Tensor, shape: tuple[int, int, int],
                     batch: int) -> torch.Tensor:
    dense = torch.nn.Conv3d(feats.shape[1], conv.weight.shape[0], conv.kernel_size, padding=conv.kernel_size // 2)
    dense = dense.double()
    dense.weight.data.copy_(conv.weight.data)
    dense.bias.data.copy_(conv.bias.data)
    vol = torch.zeros(batch, feats.shape[1], *shape, dtype=feats.dtype)
    b, x, y, z = coords.unbind(1)
    vol[b, :, x, y, z] = feats
    return dense(vol)[b, :, x, y, z]


def test_subm_conv_equals_dense_conv_at_active_sites() -> None:
    torch.manual_seed(0)
    shape = (6, 5, 4)
    pts = torch.rand(2, 40, 3) * torch.tensor(shape, dtype=torch.float32)  # includes duplicate voxels
    vox = voxelize(pts, (0.0, 0.0, 0.0), 1.0, shape)
    conv = SubMConv3d(3, 4, 3).double()
    feats = torch.randn(vox.num_sites, 3, dtype=torch.float64)
    out = conv(feats, build_rulebook(vox, 3))
    assert torch.allclose(out, _dense_reference(conv, vox.coords, feats, shape, 2), atol=1e-10)


def test_kernel_five_near_the_grid_border() -> None:
    torch.manual_seed(1)
    shape = (4, 4, 3)  # smaller than the 5-wide kernel along z
    pts = torch.rand(1, 30, 3) * torch.tensor(shape, dtype=torch.float32)
    vox = voxelize(pts, (0.0, 0.0, 0.0), 1.0, shape)
    conv = SubMConv3d(2, 2, 5).double()
    feats = torch.randn(vox.num_sites, 2, dtype=torch.float64)
    assert torch.allclose(conv(feats, build_rulebook(vox, 5)), _dense_reference(conv, vox.coords, feats, shape, 1),
                          atol=1e-10)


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
