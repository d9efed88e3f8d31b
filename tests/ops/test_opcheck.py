"""``torch.library.opcheck`` of every declared ``vg3s::`` custom op (``vg3s.ops.declarations()``) on CPU: schema,
fake (``torch.compile``'s view of the op: shapes, dtypes, strides), autograd registration and a compiled forward +
backward with dynamic shapes.

The C++ implementations run here; the splat forward, whose saved state has another layout under Triton, is
also checked with the Triton implementation under the interpreter (its fake must give that layout; the state
itself: tests/ops/test_splat.py).
"""

from __future__ import annotations

import pytest
import torch

from vg3s.interfaces import GaussianSet, VoxelGrid
from vg3s.occupancy.deformable import Pairs
from vg3s.occupancy.sparse_conv import build_rulebook, voxelize
from vg3s.occupancy.splatting import _gaussian_terms
from vg3s.ops import cpu, declarations, dropout, splat

GRID = VoxelGrid((-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), 0.5)  # 8 x 8 x 4


@pytest.fixture(scope="module", autouse=True)
def _built() -> None:
    if not cpu.available():
        pytest.fail(f"the C++ kernels did not build here: {cpu.library_error()}")


def _splat_args(impl: str, device: str | torch.device = "cpu") -> tuple:
    g = torch.Generator().manual_seed(0)
    leaves = (torch.rand(1, 6, 3, generator=g) * 3 - 1.5, 0.2 + 0.2 * torch.rand(1, 6, 3, generator=g),
              torch.randn(1, 6, 4, generator=g), torch.rand(1, 6, generator=g), torch.randn(1, 6, 17, generator=g))
    (t,) = _gaussian_terms(GaussianSet(*[v.to(device) for v in leaves]), GRID)
    tensors = [v.detach().requires_grad_() for v in (t.means, t.cinv, t.weight, t.sem)]
    return (*tensors, t.bounds, list(GRID.shape), list(GRID.lower), GRID.voxel_size, impl)


def _splat_backward_args() -> list[tuple]:
    args = _splat_args("cpp")
    out, state = splat._forward_op(*args)
    return [(*[a.detach() for a in args[:5]], state.detach(), torch.randn(out.shape), *args[5:])]


def _deform_args() -> tuple:
    g = torch.Generator().manual_seed(1)
    uv = torch.rand(1, 2, 4, 3, 2, generator=g)
    pairs = Pairs.from_projection(uv, torch.rand(1, 2, 4, 3, generator=g) < 0.7)
    n = pairs.uv.shape[0]
    maps = [torch.randn(2, h, w, 8, generator=g).requires_grad_() for h, w in ((4, 6), (2, 3))]
    return (pairs.b * 2 + pairs.s, pairs.gaussian(4), 4, pairs.uv.clone().requires_grad_(),
            torch.rand(n, 2, 2, generator=g).requires_grad_(), maps, "cpp")


def _deform_backward_args() -> list[tuple]:
    args = _deform_args()
    return [(*args[:2], args[3].detach(), args[4].detach(), [m.detach() for m in args[5]], torch.randn(4, 8), "cpp")]


def _submconv_problem() -> tuple:
    g = torch.Generator().manual_seed(2)
    vox = voxelize(torch.rand(1, 30, 3, generator=g) * 5, (0.0, 0.0, 0.0), 1.0, (5, 5, 5))
    rules = build_rulebook(vox, 3)
    x = torch.randn(vox.num_sites, 4, generator=g)
    weight = torch.randn(6, 4, 27, generator=g)  # [C_out, C_in, k^3]
    return x, weight, (rules.start, rules.out_rows, rules.in_rows)


def _submconv_args() -> list[tuple]:
    x, weight, rb = _submconv_problem()
    return [(x.requires_grad_(), weight.requires_grad_(), torch.randn(6).requires_grad_(), *rb, "cpp")]


def _submconv_backward_args() -> list[tuple]:
    x, weight, rb = _submconv_problem()
    return [(x, weight, *rb, torch.randn(x.shape[0], 6), "cpp")]


def _dropout_args() -> list[tuple]:
    seed = torch.tensor(2**40 + 1)
    return [(torch.randn(4, 33, dtype=dtype).requires_grad_(), 0.3, seed, "cpp") for dtype in dropout.CPP_DTYPES]


#: the C++ implementation's example calls of every custom op (``vg3s::<kernel>``)
EXAMPLES = {
    "splat_forward": lambda: [_splat_args("cpp")],
    "splat_backward": _splat_backward_args,
    "deform_sample": lambda: [_deform_args()],
    "deform_sample_backward": _deform_backward_args,
    "submconv": _submconv_args,
    "submconv_backward": _submconv_backward_args,
    "fps": lambda: [(torch.randn(2, 50, 3), torch.tensor([50, 20]), 7, "cpp")],
    "dropout": _dropout_args,
}
KERNELS = [k.name for op in declarations() for k in op.kernels]


def test_every_declared_custom_op_is_checked() -> None:
    assert sorted(EXAMPLES) == sorted(KERNELS)


@pytest.mark.parametrize("kernel", KERNELS)
def test_the_cpp_implementation(kernel: str) -> None:
    for args in EXAMPLES[kernel]():
        torch.library.opcheck(getattr(torch.ops.vg3s, kernel).default, args)


@pytest.mark.triton
@pytest.mark.gpu
def test_splat_ops_with_the_triton_implementation(request: pytest.FixtureRequest) -> None:
    """Under the interpreter on CPU tensors, or the CUDA implementation on a GPU."""
    pytest.importorskip("triton", reason="triton is not installed (pip install vg3s[gpu])")
    args = _splat_args("triton", request.getfixturevalue("device"))
    torch.library.opcheck(splat._forward_op, args, test_utils=("test_schema", "test_faketensor"))
    out, state = splat._forward_op(*args)
    assert state.shape == (GRID.shape[0] * GRID.shape[1] * GRID.shape[2], 19)
