"""Gaussian-to-voxel splatting (``vg3s.ops.splat``), every implementation (``impl``: torch / C++ / Triton): equality
with a naive dense reference, values, saved state and gradients (through Sigma^-1 to the Gaussians) against the
PyTorch path, edge cases, bad input and the fallback."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from vg3s.interfaces import ContractError, GaussianSet, VoxelGrid
from vg3s.occupancy import splatting
from vg3s.occupancy.splatting import splat_occupancy
from vg3s.ops import abi, checks, cpu, kernel_backend
from vg3s.ops import splat as ops_splat
from vg3s.ops.splat import OP  # noqa: F401  (the op the `impl` parametrization reads)

GRID = VoxelGrid((-3.0, -3.0, -1.0, 3.0, 3.0, 1.0), 0.5)  # 12 x 12 x 4: 6 forward tiles of the Triton kernel
NAMES = ("means", "scales", "rotations", "opacities", "semantics")


def splat_with(backend: str, gaussians: GaussianSet, grid: VoxelGrid = GRID, **kwargs) -> torch.Tensor:
    with kernel_backend(backend):
        return splat_occupancy(gaussians, grid, **kwargs)


def rodrigues(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of quaternions (w, x, y, z) via axis-angle (independent of the package's formula)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, v = q[..., :1], q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, w)
    axis = v / s.clamp(min=1e-30)
    kx, ky, kz = axis.unbind(-1)
    zero = torch.zeros_like(kx)
    k = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], -1).unflatten(-1, (3, 3))
    eye = torch.eye(3, dtype=q.dtype).expand_as(k)
    return eye + torch.sin(angle)[..., None] * k + (1 - torch.cos(angle))[..., None] * (k @ k)


def naive_splat_reference(g: GaussianSet, grid: VoxelGrid, k: float = 4.0) -> torch.Tensor:
    """Every Gaussian against every voxel centre, masked to its cube; plain autograd. ``[B, X, Y, Z, C + 1]``."""
    centres = grid.centers().to(g.means.dtype).reshape(-1, 3)                     # [V, 3]
    vidx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in grid.shape], indexing="ij"), -1).reshape(-1, 3)
    lower = torch.tensor(grid.lower, dtype=g.means.dtype)
    outs = []
    for b in range(g.means.shape[0]):
        m, s = g.means[b], g.scales[b]
        rot = rodrigues(g.rotations[b])
        sigma = rot.transpose(-1, -2) @ torch.diag_embed(s ** 2) @ rot           # R^T S^2 R
        cinv = torch.linalg.inv(sigma)
        d = m[:, None, :] - centres[None]                                        # [J, V, 3]
        e = torch.exp(-0.5 * torch.einsum("jvi,jik,jvk->jv", d, cinv, d))
        mint = torch.floor((m.detach() - lower) / grid.voxel_size).long()
        r = torch.ceil(s.detach().max(-1).values * k / grid.voxel_size).clamp(min=1).long()
        inside = ((vidx[None] - mint[:, None]).abs().max(-1).values <= r[:, None])
        e = e * inside
        p = (2 * math.pi) ** -1.5 * torch.linalg.det(cinv).sqrt()[:, None] * e * g.opacities[b][:, None]
        c = torch.softmax(g.semantics[b], -1)
        alpha = 1 - torch.prod(1 - e, dim=0)
        psum = p.sum(0)
        n_ch = c.shape[1]
        mix = torch.where(psum[:, None] > 1e-9, (p.T @ c) / psum.clamp(min=1e-30)[:, None], 1.0 / n_ch)
        outs.append(torch.cat([mix * alpha[:, None], 1 - alpha[:, None]], -1).view(*grid.shape, n_ch + 1))
    return torch.stack(outs)


def random_gaussians(b: int = 2, j: int = 40, seed: int = 0, dtype=torch.float32, grid: VoxelGrid = GRID,
                     on_centre: bool = False) -> GaussianSet:
    """Rotated, anisotropic Gaussians; some cross the border, some sit outside the grid (two far away, one just
    outside with its cube reaching in), one tiny (radius clamped to 1 voxel); ``on_centre``: one exactly on a
    voxel centre (E = 1)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(grid.pc_range[:3]), torch.tensor(grid.pc_range[3:])
    span = hi - lo
    means = lo - 0.3 * span + torch.rand(b, j, 3, generator=g) * 1.6 * span   # ~40% outside the box
    means[:, :2] = torch.tensor([40.0, -40.0, 0.0])                            # far outside: contribute nothing
    means[:, 2] = torch.tensor([float(hi[0]) + 0.1, 0.0, 0.2])                 # just outside, cube reaches in
    if on_centre:
        means[:, 4] = lo + 0.75 * grid.voxel_size * 2                          # the centre of voxel (1, 1, 1)
    scales = 0.05 + torch.rand(b, j, 3, generator=g) * torch.tensor([0.6, 0.3, 0.2])
    scales[:, 3] = torch.tensor([0.02, 0.02, 0.02])                           # radius clamps to 1
    rotations = torch.randn(b, j, 4, generator=g)
    opacities = torch.rand(b, j, generator=g)
    semantics = 2 * torch.randn(b, j, 17, generator=g)
    return GaussianSet(*[t.to(dtype) for t in (means, scales, rotations, opacities, semantics)])


def fields(g: GaussianSet) -> list[torch.Tensor]:
    return [getattr(g, name) for name in NAMES]


def with_grad(g: GaussianSet, device: torch.device | str = "cpu") -> tuple[GaussianSet, list[torch.Tensor]]:
    leaves = [t.detach().to(device).clone().requires_grad_() for t in fields(g)]
    return GaussianSet(*leaves), leaves


@pytest.fixture(scope="module", autouse=True)
def _kernel_built() -> None:
    if cpu.load_library() is None:
        pytest.fail("the C++ splatting kernel did not build on this machine (a C++ compiler is required for "
                    f"kernels.backend=native): {cpu.library_error()}")


def test_matches_naive_reference_values_and_gradients(impl) -> None:
    gs = random_gaussians()
    g1, l1 = with_grad(gs, impl.device)
    g2, l2 = with_grad(gs)
    with impl.run():
        out = splat_occupancy(g1, GRID)
    ref = naive_splat_reference(g2, GRID)
    assert out.shape == (2, *GRID.shape, 18) and out.dtype == torch.float32
    assert (out.cpu() - ref).abs().max().item() <= 1e-5
    assert torch.allclose(out.sum(-1).cpu(), torch.ones(()), atol=1e-5)  # a distribution over 18 labels
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    (out * w.to(impl.device)).sum().backward()
    (ref * w).sum().backward()
    for name, a, b in zip(NAMES, l1, l2):
        assert torch.allclose(a.grad.cpu(), b.grad, rtol=1e-3, atol=1e-4 * b.grad.abs().max()), name


@pytest.mark.impls("cpp", "triton")
def test_values_and_gradients_match_the_pytorch_path(impl) -> None:
    _, leaves = with_grad(random_gaussians(b=1, on_centre=True), impl.device)
    with kernel_backend("torch"):
        want = splat_occupancy(GaussianSet(*leaves), GRID)
    grad = torch.randn(want.shape, generator=torch.Generator().manual_seed(1)).to(impl.device)
    want_grads = torch.autograd.grad(want, leaves, grad)
    with impl.run():
        got = splat_occupancy(GaussianSet(*leaves), GRID)
    assert got.shape == want.shape == (1, *GRID.shape, 18)
    assert (got - want).abs().max().item() <= 1e-5
    for name, a, b in zip(NAMES, torch.autograd.grad(got, leaves, grad), want_grads):
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-4 * b.abs().max()), name
    assert all(float(g[:, :2].abs().max()) == 0.0 for g in want_grads)  # far away: no gradient


@pytest.mark.impls("cpp", "triton")
def test_the_saved_state_has_the_layout_the_fake_gives(impl) -> None:
    """C++: ``[X, C + 2, Y, Zp]`` flat, the kernel's own count; Triton: the PyTorch path's ``[V, C + 2]``."""
    _, leaves = with_grad(random_gaussians(b=1, on_centre=True), impl.device)
    (t,) = splatting._gaussian_terms(GaussianSet(*leaves), GRID)
    args = [v.detach() for v in (t.means, t.cinv, t.weight, t.sem)] + [t.bounds]
    _, state = ops_splat._forward_op(*args, list(GRID.shape), list(GRID.lower), GRID.voxel_size, impl.name)
    assert state.shape == ops_splat._forward_fake(*args, list(GRID.shape), [], 0.0, impl.name)[1].shape
    if impl.name == "cpp":
        assert state.shape == ops_splat._state_shape("cpp", 17, list(GRID.shape))
        assert state.numel() == abi.call(ops_splat.C_STATE_NUMEL, "splat", C=17, X=GRID.shape[0], Y=GRID.shape[1],
                                         Z=GRID.shape[2])  # the kernel's own count
        return
    _, want_state = ops_splat._torch_forward(*args, ops_splat._Grid(GRID.shape, GRID.lower, GRID.voxel_size))
    assert state.shape == want_state.shape == (math.prod(GRID.shape), 19)  # the same [V, C + 2] layout
    assert (state - want_state).abs().max().item() <= 1e-5


@pytest.mark.impls("cpp", "triton")
def test_the_native_kernel_agrees_with_torch_and_outside_gaussians_do_nothing(impl) -> None:
    gs = GaussianSet(*impl.to(*fields(random_gaussians(b=1, j=30, seed=3))))
    with impl.run():
        a = splat_occupancy(gs, GRID)
    b = splat_with("torch", gs)
    assert (a - b).abs().max().item() <= 1e-6
    # the two far-away Gaussians (index 0 and 1) change nothing, and get no gradient
    keep = torch.arange(2, 30)
    sub = GaussianSet(*[t[:, keep] for t in fields(gs)])
    g, leaves = with_grad(gs, impl.device)
    with impl.run():
        assert torch.equal(splat_occupancy(sub, GRID), a)
        splat_occupancy(g, GRID)[..., :17].sum().backward()
    assert all(float(t.grad[:, :2].abs().max()) == 0.0 for t in leaves)
    assert float(leaves[0].grad[:, 2].abs().max()) > 0  # the just-outside one reaches in


@pytest.mark.impls(dtype=torch.float64)
def test_gradcheck_float64(impl) -> None:
    # means kept 0.1-0.4 voxels inside a voxel so finite differences never move a cube
    g = torch.Generator().manual_seed(11)
    grid = VoxelGrid((-1.0, -1.0, -0.5, 1.0, 1.0, 1.0), 0.5)  # 4 x 4 x 3
    idx = torch.tensor([[[1, 1, 0], [2, 3, 1], [0, 2, 2]]], dtype=torch.float64)
    means = (idx + 0.1 + 0.3 * torch.rand(1, 3, 3, generator=g, dtype=torch.float64)) * 0.5 + torch.tensor(
        grid.lower, dtype=torch.float64)
    scales = 0.2 + 0.3 * torch.rand(1, 3, 3, generator=g, dtype=torch.float64)
    leaves = [t.requires_grad_() for t in (
        means, scales, torch.randn(1, 3, 4, generator=g, dtype=torch.float64),
        0.2 + 0.6 * torch.rand(1, 3, generator=g, dtype=torch.float64),
        torch.randn(1, 3, 17, generator=g, dtype=torch.float64))]

    def fn(*ts):
        with impl.run():
            return splat_occupancy(GaussianSet(*ts), grid, scale_multiplier=2.0)

    assert fn(*leaves).dtype == torch.float64
    assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_negligible_probability_gives_uniform_semantics_without_gradient(impl) -> None:
    # one Gaussian with opacity 1e-12: E is large at its centre but sum p <= 1e-9 -> [1/17] * 17 * alpha
    grid = VoxelGrid((0.0, 0.0, 0.0, 1.5, 1.5, 1.5), 0.5)
    g, leaves = with_grad(GaussianSet(torch.tensor([[[0.75, 0.75, 0.75]]]), torch.full((1, 1, 3), 0.3),
                                      torch.tensor([[[1.0, 0.0, 0.0, 0.0]]]), torch.tensor([[1e-12]]),
                                      torch.randn(1, 1, 17)), impl.device)
    with impl.run():
        out = splat_occupancy(g, grid)
    alpha = 1 - out[..., 17]
    assert float(alpha[0, 1, 1, 1].detach()) == pytest.approx(1.0)
    assert torch.allclose(out[..., :17], (alpha / 17)[..., None].expand(-1, -1, -1, -1, 17), atol=1e-7)
    out[..., :17].sum().backward()
    assert float(leaves[4].grad.abs().max()) == 0.0


def test_nothing_inside_and_no_gaussians_give_the_empty_grid_and_no_gradient(impl) -> None:
    grid = VoxelGrid((0.0, 0.0, 0.0, 2.5, 3.5, 1.5), 0.5)  # 5 x 7 x 3: partial tiles on every axis
    _, leaves = with_grad(random_gaussians(b=1, j=6, seed=2, grid=grid, on_centre=True), impl.device)
    with torch.no_grad():
        leaves[0][:] += 100.0  # every Gaussian far outside
    with impl.run():
        out = splat_occupancy(GaussianSet(*leaves), grid)[0]
        none = splat_occupancy(GaussianSet(*impl.to(torch.zeros(1, 0, 3), torch.ones(1, 0, 3), torch.ones(1, 0, 4),
                                                    torch.ones(1, 0), torch.zeros(1, 0, 17))), GRID)
    assert torch.equal(out[..., 17], torch.ones(grid.shape, device=impl.device))
    assert torch.equal(out[..., :17], torch.zeros(*grid.shape, 17, device=impl.device))
    grads = torch.autograd.grad(out.sum(), leaves)
    assert all(torch.equal(g, torch.zeros_like(g)) for g in grads)
    assert torch.equal(none[..., 17], torch.ones(1, *GRID.shape, device=impl.device))
    assert float(none[..., :17].abs().max()) == 0


@pytest.mark.triton
@pytest.mark.gpu
def test_the_triton_launcher_takes_no_gaussians_and_refuses_int64_bounds(device: torch.device) -> None:
    pytest.importorskip("triton", reason="triton is not installed (pip install vg3s[gpu])")
    from vg3s.ops.triton import splat

    grid = VoxelGrid((0.0, 0.0, 0.0, 2.5, 3.5, 1.5), 0.5)
    (t,) = splatting._gaussian_terms(random_gaussians(b=1, j=6, seed=2, grid=grid, on_centre=True), grid)
    args = [v.detach()[:0].to(device) for v in (t.means, t.cinv, t.weight, t.sem, t.bounds)]  # J = 0
    empty, state = splat.forward(*args, grid.shape, grid.lower, grid.voxel_size)
    want = torch.cat([torch.zeros(*grid.shape, 17), torch.ones(*grid.shape, 1)], -1).to(device)
    assert torch.equal(empty, want) and torch.allclose(state[:, :17], torch.full((1,), 1 / 17, device=device))
    with pytest.raises(ContractError, match="bounds must be int32"):
        splat.forward(*args[:4], args[4].long(), grid.shape, grid.lower, grid.voxel_size)


def test_batch_equals_per_sample() -> None:
    gs = random_gaussians(b=3, j=20, seed=5)
    out = splat_occupancy(gs, GRID)
    for i in range(3):
        one = GaussianSet(*[t[i:i + 1] for t in fields(gs)])
        assert torch.equal(splat_occupancy(one, GRID)[0], out[i])


def test_native_forward_is_identical_for_any_thread_count() -> None:
    gs = random_gaussians(b=1, j=60, seed=7)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = splat_with("native", gs)
        torch.set_num_threads(2)
        two = splat_with("native", gs)
    finally:
        torch.set_num_threads(before)
    assert torch.equal(one, two)


@pytest.mark.parametrize("field, fix", [("means", "nan"), ("scales", "inf"), ("rotations", "nan"),
                                        ("opacities", "inf"), ("semantics", "nan")])
def test_non_finite_input_raises_when_the_checks_run(field, fix) -> None:
    gs = random_gaussians(b=1, j=5)
    getattr(gs, field).view(-1)[0] = float(fix)
    with pytest.raises(ContractError, match=f"GaussianSet.{field} has 1 NaN/inf"):
        splat_occupancy(gs, GRID)
    with checks.finite_checks(False):  # a training step between two checked ones: no host synchronisation
        splat_occupancy(gs, GRID)


def test_bad_arguments_raise() -> None:
    gs = random_gaussians(b=1, j=5)
    gs.scales[0, 0, 0] = 0.0
    with pytest.raises(ContractError, match="scales must be > 0"):
        splat_occupancy(gs, GRID)
    with checks.finite_checks(False):
        splat_occupancy(gs, GRID)
    gs = random_gaussians(b=1, j=5)
    with pytest.raises(ContractError, match="scale_multiplier"):
        splat_occupancy(gs, GRID, scale_multiplier=0.0)
    with pytest.raises(ContractError, match="kernels.backend must be one of auto, native, torch"):
        splat_with("cuda", gs)


def test_missing_compiler_falls_back_with_one_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cpu, "_STATE", cpu.KernelState())
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    monkeypatch.setenv("VG3S_CACHE_DIR", "/nonexistent-dir")
    gs = random_gaussians(b=1, j=10, seed=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        a = splat_occupancy(gs, GRID)
        b = splat_occupancy(gs, GRID)
    assert len([w for w in caught if "pure-PyTorch" in str(w.message)]) == 1
    assert torch.equal(a, b)
    assert torch.equal(a, splat_with("torch", gs))
    with pytest.raises(ContractError, match="splat: kernels.backend=native, but the C.. CPU kernels could not be "
                                            "built.*install a C.. compiler.*kernels.backend=auto"):
        splat_with("native", gs)


def test_autocast_changes_nothing() -> None:
    gs = random_gaussians(b=1, j=12, seed=9)
    plain = splat_occupancy(gs, GRID)
    with torch.autocast("cpu", torch.bfloat16):
        assert torch.equal(splat_occupancy(gs, GRID), plain)
