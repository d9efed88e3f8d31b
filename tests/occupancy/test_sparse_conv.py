"""Sub-manifold sparse conv (C++ kernel and pure PyTorch): equals a dense Conv3d on the mean-voxelized
features; the two paths agree in values and gradients."""

from __future__ import annotations

import pytest
import torch

from vg3s.interfaces import ContractError
from vg3s.occupancy.sparse_conv import Rulebook, SparseConvEncoder, SubMConv3d, build_rulebook, voxelize
from vg3s.ops import cpu, kernel_backend
from vg3s.ops.spconv import _submconv_op

BACKENDS = ("native", "torch")


def conv_with(backend: str, conv: SubMConv3d, x: torch.Tensor, rules: Rulebook) -> torch.Tensor:
    with kernel_backend(backend):
        return conv(x, rules)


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


@pytest.mark.parametrize("backend", BACKENDS)
def test_subm_conv_equals_dense_conv_at_active_sites(backend: str) -> None:
    torch.manual_seed(0)
    shape = (6, 5, 4)
    pts = torch.rand(2, 40, 3) * torch.tensor(shape, dtype=torch.float32)  # includes duplicate voxels
    vox = voxelize(pts, (0.0, 0.0, 0.0), 1.0, shape)
    conv = SubMConv3d(3, 4, 3).double()
    feats = torch.randn(vox.num_sites, 3, dtype=torch.float64)
    out = conv_with(backend, conv, feats, build_rulebook(vox, 3))
    assert torch.allclose(out, _dense_reference(conv, vox.coords, feats, shape, 2), atol=1e-10)


@pytest.mark.parametrize("backend", BACKENDS)
def test_kernel_five_near_the_grid_border(backend: str) -> None:
    torch.manual_seed(1)
    shape = (4, 4, 3)  # smaller than the 5-wide kernel along z
    pts = torch.rand(1, 30, 3) * torch.tensor(shape, dtype=torch.float32)
    vox = voxelize(pts, (0.0, 0.0, 0.0), 1.0, shape)
    conv = SubMConv3d(2, 2, 5).double()
    feats = torch.randn(vox.num_sites, 2, dtype=torch.float64)
    out = conv_with(backend, conv, feats, build_rulebook(vox, 5))
    assert torch.allclose(out, _dense_reference(conv, vox.coords, feats, shape, 1), atol=1e-10)


def _random_sites(n_points: int, shape: tuple[int, int, int], seed: int):
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(1, n_points, 3, generator=g) * torch.tensor(shape, dtype=torch.float32)
    return voxelize(pts, (0.0, 0.0, 0.0), 1.0, shape)


def test_cpp_kernel_passes_gradcheck() -> None:
    vox = _random_sites(25, (4, 4, 3), seed=2)
    rules = build_rulebook(vox, 3)
    x = torch.randn(vox.num_sites, 3, dtype=torch.float64, requires_grad=True)
    kern = torch.randn(5, 3, 27, dtype=torch.float64, requires_grad=True)  # [C_out, C_in, k^3]
    bias = torch.randn(5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda x, k, b: _submconv_op(x, k, b, rules.start, rules.out_rows, rules.in_rows, "cpp"), (x, kern, bias))


@pytest.mark.parametrize(("c_in", "c_out", "dtype"), [(64, 64, torch.float32), (128, 128, torch.float32),
                                                      (24, 40, torch.float32), (8, 32, torch.float64)])
def test_native_and_torch_paths_agree(c_in: int, c_out: int, dtype: torch.dtype) -> None:
    # 64 and 128 output channels take the kernel's register-blocked paths (forward and weight gradient), 40 its
    # generic ones; float64 with C_out = 32 (four 8-double vectors) the blocked weight gradient in double
    vox = _random_sites(2000, (20, 20, 4), seed=3)
    rules = build_rulebook(vox, 5)
    conv = SubMConv3d(c_in, c_out, 5).to(dtype)
    x = torch.randn(vox.num_sites, c_in, dtype=dtype, requires_grad=True)
    grad = torch.randn(vox.num_sites, c_out, dtype=dtype)
    results = []
    for backend in BACKENDS:
        out = conv_with(backend, conv, x, rules)
        results.append((out, *torch.autograd.grad(out, [x, conv.weight, conv.bias], grad)))
    for a, b in zip(*results):
        assert torch.allclose(a.detach(), b.detach(), rtol=1e-4, atol=1e-4 * float(a.detach().abs().max()))


def test_native_forward_does_not_depend_on_the_thread_count() -> None:
    vox = _random_sites(500, (10, 10, 4), seed=4)
    rules = build_rulebook(vox, 5)
    conv = SubMConv3d(16, 16, 5)
    x = torch.randn(vox.num_sites, 16)
    threads = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 3):
            torch.set_num_threads(n)
            outs.append(conv_with("native", conv, x, rules))
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(outs[0], outs[1])


def test_without_a_compiler_the_torch_path_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    vox = _random_sites(100, (6, 6, 3), seed=5)
    rules = build_rulebook(vox, 3)
    conv = SubMConv3d(4, 4, 3)
    x = torch.randn(vox.num_sites, 4)
    want = conv_with("torch", conv, x, rules)
    monkeypatch.setattr(cpu, "_STATE", cpu.KernelState())
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    monkeypatch.setenv("VG3S_CACHE_DIR", "/nonexistent-dir")
    with pytest.warns(RuntimeWarning, match="pure-PyTorch"):
        assert torch.equal(conv_with("auto", conv, x, rules), want)
    with pytest.raises(ContractError, match="submconv: kernels.backend=native, but the C.. CPU kernels could not"):
        conv_with("native", conv, x, rules)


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
