"""Multi-level deformable sampling (``vg3s.ops.deform``), every implementation (``impl``: torch / C++ / Triton):
equals ``grid_sample`` over all cameras; the native kernels agree with the PyTorch path in values and gradients
(feature maps, uv, weights); shared sampling levels; the C++ kernel's gradcheck, thread independence, group
limit and fallback."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from vg3s.interfaces import ContractError
from vg3s.occupancy.deformable import Pairs, aggregate
from vg3s.ops import cpu, kernel_backend
from vg3s.ops.deform import OP, SamplingLevels, _sample_op  # noqa: F401  (OP: what the `impl` parametrization reads)


def aggregate_with(backend: str, *args) -> torch.Tensor:
    with kernel_backend(backend):
        return aggregate(*args)


@pytest.mark.impls(dtype=torch.float64)
def test_aggregate_equals_grid_sample_over_all_cameras(impl) -> None:
    torch.manual_seed(0)
    b, s, a, p, l, g, d = 2, 3, 6, 4, 2, 2, 8
    levels = [torch.randn(b, s, d, 5, 7, dtype=torch.float64), torch.randn(b, s, d, 3, 4, dtype=torch.float64)]
    uv = torch.rand(b, s, a, p, 2, dtype=torch.float64) * 1.2 - 0.1  # some taps fall off the map
    valid = torch.rand(b, s, a, p) < 0.5
    pairs = Pairs.from_projection(uv, valid)
    w = torch.rand(len(pairs.b), l, g, dtype=torch.float64)
    with impl.run():
        out = aggregate(levels, pairs, w, a)
    dense_w = torch.zeros(b, a, s, p, l, g, dtype=torch.float64).index_put((pairs.b, pairs.a, pairs.s, pairs.p), w)
    want = torch.zeros(b, a, g, d // g, dtype=torch.float64)
    for lvl, x in enumerate(levels):
        smp = F.grid_sample(x.flatten(0, 1), (2 * uv - 1).view(b * s, a * p, 1, 2), align_corners=False)
        want += torch.einsum("bsgdap,baspg->bagd", smp.view(b, s, g, d // g, a, p), dense_w[..., lvl, :])
    assert torch.allclose(out, want.reshape(b, a, d), atol=1e-10)


def _sampling_problem(b: int, s: int, a: int, p: int, g: int, d: int, sizes: list[tuple[int, int]],
                      dtype: torch.dtype, seed: int):
    gen = torch.Generator().manual_seed(seed)
    levels = [torch.randn(b, s, d, h, w, dtype=dtype, generator=gen, requires_grad=True) for h, w in sizes]
    uv = (torch.rand(b, s, a, p, 2, dtype=dtype, generator=gen) * 1.2 - 0.1).requires_grad_()  # some taps off
    valid = torch.rand(b, s, a, p, generator=gen) < 0.4
    w = torch.rand(int(valid.sum()), len(sizes), g, dtype=dtype, generator=gen, requires_grad=True)
    return levels, uv, valid, w


def test_fused_sampling_passes_gradcheck() -> None:
    levels, uv, valid, w = _sampling_problem(2, 2, 3, 3, 2, 4, [(4, 5), (2, 3)], torch.float64, seed=1)
    pairs = Pairs.from_projection(uv.detach(), valid)
    maps = [x.detach().permute(0, 1, 3, 4, 2).flatten(0, 1).contiguous().requires_grad_() for x in levels]
    img, gid = pairs.b * 2 + pairs.s, pairs.gaussian(3)
    coords = pairs.uv.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda c, wt, *m: _sample_op(img, gid, 6, c, wt, list(m), "cpp"),
                                    (coords, w.detach().clone().requires_grad_(), *maps))


def test_the_cpp_kernel_and_the_torch_path_agree_in_float32() -> None:
    results = []
    for backend in ("native", "torch"):
        levels, uv, valid, w = _sampling_problem(1, 6, 400, 13, 4, 64, [(28, 56), (14, 28), (7, 14), (4, 7)],
                                                 torch.float32, seed=2)
        out = aggregate_with(backend, levels, Pairs.from_projection(uv, valid), w, 400)
        grad = torch.randn(out.shape, generator=torch.Generator().manual_seed(3))
        results.append((out, *torch.autograd.grad(out, [*levels, uv, w], grad)))
    for a, b in zip(*results):
        assert torch.allclose(a.detach(), b.detach(), rtol=1e-4, atol=1e-4 * float(a.detach().abs().max()))


@pytest.mark.impls(dtype=torch.float64)
def test_shared_sampling_levels_convert_once_and_give_the_same_values_and_gradients(impl) -> None:
    """Two aggregations (two blocks) over one SamplingLevels equal two over the plain list, gradients summed."""
    levels, uv, valid, w = _sampling_problem(1, 3, 40, 5, 2, 8, [(6, 9), (3, 5)], torch.float64, seed=5)
    shared = SamplingLevels(levels)
    with impl.run():
        pairs = Pairs.from_projection(uv, valid)
        got = aggregate(shared, pairs, w, 40) + 2 * aggregate(shared, pairs, w * 0.5, 40)
        pairs = Pairs.from_projection(uv, valid)  # a second graph
        want = aggregate(levels, pairs, w, 40) + 2 * aggregate(levels, pairs, w * 0.5, 40)
    assert len(shared._converted) == 1  # one (dtype, layout) copy, made by the first call
    maps = shared.converted(torch.float64, "channels_last" if impl.name != "torch" else "stacked")
    assert all(m is c for m, c in zip(maps, next(iter(shared._converted.values()))))
    grad = torch.randn(got.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    inputs = [*levels, uv, w]
    for a, b in zip(torch.autograd.grad(got, inputs, grad), torch.autograd.grad(want, inputs, grad)):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(got, want)


def test_native_sampling_forward_does_not_depend_on_the_thread_count() -> None:
    levels, uv, valid, w = _sampling_problem(2, 3, 50, 5, 4, 16, [(9, 15), (5, 8)], torch.float32, seed=4)
    pairs = Pairs.from_projection(uv.detach(), valid)
    threads = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 3):
            torch.set_num_threads(n)
            outs.append(aggregate_with("native", [x.detach() for x in levels], pairs, w.detach(), 50))
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(outs[0], outs[1])


def test_sampling_falls_back_to_torch_without_a_compiler(monkeypatch: pytest.MonkeyPatch) -> None:
    levels, uv, valid, w = _sampling_problem(1, 2, 20, 4, 2, 8, [(6, 9)], torch.float32, seed=5)
    levels, w = [x.detach() for x in levels], w.detach()
    pairs = Pairs.from_projection(uv.detach(), valid)
    want = aggregate_with("torch", levels, pairs, w, 20)
    monkeypatch.setattr(cpu, "_STATE", cpu.KernelState())
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    monkeypatch.setenv("VG3S_CACHE_DIR", "/nonexistent-dir")
    with pytest.warns(RuntimeWarning, match="pure-PyTorch"):
        assert torch.equal(aggregate_with("auto", levels, pairs, w, 20), want)
    with pytest.raises(ContractError, match="deformable sampling: kernels.backend=native, but the C.. CPU kernels "
                                            "could not be built"):
        aggregate_with("native", levels, pairs, w, 20)


def test_more_groups_than_the_cpp_kernel_takes_use_the_torch_path_or_raise_under_native() -> None:
    levels, uv, valid, w = _sampling_problem(1, 2, 10, 3, 65, 65, [(4, 6)], torch.float32, seed=6)
    pairs = Pairs.from_projection(uv.detach(), valid)
    assert torch.equal(aggregate_with("auto", levels, pairs, w, 10), aggregate_with("torch", levels, pairs, w, 10))
    with pytest.raises(ContractError, match="at most 64 attention groups, got 65"):
        aggregate_with("native", levels, pairs, w, 10)


@pytest.mark.impls("cpp", "triton")
@pytest.mark.parametrize(("groups", "dim"), [(4, 16), (3, 12)], ids=["pow2", "padded"])
def test_values_and_gradients_match_the_pytorch_path(impl, groups: int, dim: int) -> None:
    # (3, 12): 3 groups of 4 channels, padded to a 4 x 4 tile in the kernels
    g = torch.Generator().manual_seed(groups)
    b, s, a, p = 1, 3, 12, 5
    sizes = [(6, 9), (3, 5)]
    levels = [torch.randn(b, s, dim, h, w, generator=g).to(impl.device).requires_grad_() for h, w in sizes]
    uv = (torch.rand(b, s, a, p, 2, generator=g) * 1.2 - 0.1).to(impl.device).requires_grad_()  # some taps off the map
    valid = (torch.rand(b, s, a, p, generator=g) < 0.4).to(impl.device)
    valid[0, :, 3] = False  # a Gaussian with no pair: its row stays 0
    weights = torch.rand(int(valid.sum()), len(sizes), groups, generator=g).to(impl.device).requires_grad_()
    pairs = Pairs.from_projection(uv, valid)
    with kernel_backend("torch"):
        want = aggregate(levels, pairs, weights, a)
    grad = torch.randn(want.shape, generator=g).to(impl.device)
    inputs = [*levels, uv, weights]
    want_grads = torch.autograd.grad(want, inputs, grad, retain_graph=True)  # pairs.uv is shared
    with impl.run():
        got = aggregate(levels, pairs, weights, a)
    assert torch.equal(got[0, 3], torch.zeros(dim, device=impl.device))
    for x, y in zip((got, *torch.autograd.grad(got, inputs, grad)), (want, *want_grads)):
        assert torch.allclose(x.detach(), y.detach(), rtol=1e-4, atol=1e-4 * float(y.detach().abs().max()))



@pytest.mark.triton
@pytest.mark.gpu
def test_the_triton_launcher_takes_no_pairs_and_refuses_bad_input(device: torch.device) -> None:
    pytest.importorskip("triton", reason="triton is not installed (pip install vg3s[gpu])")
    from vg3s.ops.triton import deform

    maps = [torch.randn(2, 4, 5, 8, device=device)]
    none = torch.zeros(0, dtype=torch.int64, device=device)
    uv, w = torch.zeros(0, 2, device=device), torch.zeros(0, 1, 2, device=device)
    assert torch.equal(deform.forward(none, none, 3, uv, w, maps), torch.zeros(3, 8, device=device))
    g_uv, g_w, (g_map,) = deform.backward(none, none, uv, w, maps, torch.ones(3, 8, device=device))
    assert g_uv.shape == (0, 2) and g_w.shape == (0, 1, 2) and torch.equal(g_map, torch.zeros_like(maps[0]))
    with pytest.raises(ContractError, match="G dividing D"):
        deform.forward(none, none, 3, uv, torch.zeros(0, 1, 3, device=device), maps)
    with pytest.raises(ContractError, match=r"maps\[0\] must be float32"):
        deform.forward(none, none, 3, uv, w, [maps[0].double()])
