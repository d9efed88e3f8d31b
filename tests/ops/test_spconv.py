"""Sub-manifold sparse conv (``vg3s.ops.spconv``), every implementation (``impl``: torch / C++ / Triton): equals a
dense Conv3d on the mean-voxelized features; the native kernels agree with the PyTorch path in values and
gradients (x, weight, bias); the C++ kernel's gradcheck, thread independence and fallback."""

from __future__ import annotations

import pytest
import torch

from vg3s.interfaces import ContractError
from vg3s.occupancy.sparse_conv import Rulebook, SubMConv3d, build_rulebook, voxelize
from vg3s.ops import cpu, kernel_backend
from vg3s.ops.spconv import OP, _submconv_op  # noqa: F401  (OP: what the `impl` parametrization reads)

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


@pytest.mark.impls(dtype=torch.float64)
@pytest.mark.parametrize(("seed", "shape", "points", "c_in", "c_out", "k"), [
    (0, (6, 5, 4), (2, 40), 3, 4, 3),  # includes duplicate voxels
    (1, (4, 4, 3), (1, 30), 2, 2, 5),  # a 5-wide kernel near the grid border: wider than the grid along z
], ids=["k3", "k5-near-the-border"])
def test_subm_conv_equals_dense_conv_at_active_sites(impl, seed: int, shape: tuple[int, int, int],
                                                     points: tuple[int, int], c_in: int, c_out: int, k: int) -> None:
    torch.manual_seed(seed)
    pts = torch.rand(*points, 3) * torch.tensor(shape, dtype=torch.float32)
    vox = voxelize(pts, (0.0, 0.0, 0.0), 1.0, shape)
    conv = SubMConv3d(c_in, c_out, k).double()
    feats = torch.randn(vox.num_sites, c_in, dtype=torch.float64)
    with impl.run():
        out = conv(feats, build_rulebook(vox, k))
    assert torch.allclose(out, _dense_reference(conv, vox.coords, feats, shape, points[0]), atol=1e-10)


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
def test_the_cpp_kernel_and_the_torch_path_agree(c_in: int, c_out: int, dtype: torch.dtype) -> None:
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


@pytest.mark.impls("cpp", "triton")
@pytest.mark.parametrize(("c_in", "c_out", "k"), [(40, 24, 3), (3, 5, 5)])
def test_values_and_gradients_match_the_pytorch_path(impl, c_in: int, c_out: int, k: int) -> None:
    # 40 input channels: two BK = 32 steps of the gather-GEMM; 24 / 5 output channels: masked column tiles
    g = torch.Generator().manual_seed(c_in)
    shape = (7, 6, 4)
    # duplicate voxels too
    pts = (torch.rand(2, 60, 3, generator=g) * torch.tensor(shape, dtype=torch.float32)).to(impl.device)
    vox = voxelize(pts, (0.0, 0.0, 0.0), 1.0, shape)
    rules = build_rulebook(vox, k)
    conv = SubMConv3d(c_in, c_out, k).to(impl.device)
    x = torch.randn(vox.num_sites, c_in, generator=g).to(impl.device).requires_grad_()
    grad = torch.randn(x.shape[0], c_out, generator=g).to(impl.device)
    with kernel_backend("torch"):
        want = conv(x, rules)
    want_grads = torch.autograd.grad(want, [x, conv.weight, conv.bias], grad)
    with impl.run():
        got = conv(x, rules)
    got_grads = torch.autograd.grad(got, [x, conv.weight, conv.bias], grad)
    for a, b in zip((got, *got_grads), (want, *want_grads)):
        assert torch.allclose(a.detach(), b.detach(), rtol=1e-4, atol=1e-4 * float(b.detach().abs().max()))


@pytest.mark.triton
@pytest.mark.gpu
def test_the_triton_launcher_takes_an_empty_rulebook_and_refuses_bad_input(device: torch.device) -> None:
    pytest.importorskip("triton", reason="triton is not installed (pip install vg3s[gpu])")
    from vg3s.ops.triton import spconv

    x = torch.randn(0, 4, device=device)
    kernels = torch.randn(27, 4, 6, device=device)
    empty = torch.zeros(0, dtype=torch.int64, device=device)
    start = torch.zeros(28, dtype=torch.int64)
    assert spconv.forward(x, kernels, torch.zeros(6, device=device), start, empty, empty).shape == (0, 6)
    g_x, g_k, g_b = spconv.backward(x, kernels, start, empty, empty, torch.zeros(0, 6, device=device))
    assert g_x.shape == (0, 4) and torch.equal(g_k, torch.zeros_like(kernels)) and g_b.shape == (6,)
    with pytest.raises(ContractError, match="x must be float32"):
        spconv.forward(x.double(), kernels, torch.zeros(6, device=device), start, empty, empty)
    with pytest.raises(ContractError, match=r"kernels \[K, C_in, C_out\]"):
        spconv.forward(x, kernels[:, :3], torch.zeros(6, device=device), start, empty, empty)


@pytest.mark.parametrize("batch", [1, 3])
def test_the_dense_table_and_the_binary_search_build_the_same_rulebook(batch: int) -> None:
    g = torch.Generator().manual_seed(batch)
    shape = (9, 7, 4)
    vox = voxelize(torch.rand(batch, 80, 3, generator=g) * torch.tensor(shape, dtype=torch.float32), (0.0, 0.0, 0.0),
                   1.0, shape)
    dense, searched = build_rulebook(vox, 5), build_rulebook(vox, 5, dense_max=0)
    for name in ("start", "out_rows", "in_rows"):
        assert torch.equal(getattr(dense, name), getattr(searched, name)), name


@pytest.mark.parametrize("pairs", [1, 5, 6, 7, 13])
def test_the_native_forward_takes_any_number_of_pairs_per_offset(pairs: int) -> None:
    # the kernel works in tiles of several pairs of one offset: a remainder of every size must come out right
    n, c = 16, 64
    g = torch.Generator().manual_seed(pairs)
    out_rows = torch.randperm(n, generator=g)[:pairs].sort().values
    in_rows = torch.randint(0, n, (pairs,), generator=g)
    start = torch.tensor([0, pairs, pairs])  # K = 2 offsets, the second one empty
    weight = torch.randn(c, c, 2, generator=g)
    bias = torch.randn(c, generator=g)
    x = torch.randn(n, c, generator=g)
    want = bias.expand(n, c).clone().index_add_(0, out_rows, x[in_rows] @ weight[:, :, 0].T)
    got = _submconv_op(x, weight, bias, start, out_rows, in_rows, "cpp")
    torch.testing.assert_close(got, want)
