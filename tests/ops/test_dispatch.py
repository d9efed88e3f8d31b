"""The dispatch layer: which implementation each op runs per ``kernels.backend``, device and dtype; that the
chosen custom op really runs (C++ on CPU here, Triton on CUDA when a GPU is present); the setting's scope."""

from __future__ import annotations

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from vg3s.interfaces import ContractError, GaussianSet, VoxelGrid
from vg3s.occupancy.deformable import Pairs, aggregate
from vg3s.occupancy.sparse_conv import SubMConv3d, build_rulebook, voxelize
from vg3s.occupancy.splatting import splat_occupancy
from vg3s.ops import (
    BACKENDS,
    cpu,
    declarations,
    dispatch,
    get_kernel_backend,
    kernel_backend,
    set_kernel_backend,
)
from vg3s.ops.dropout import dropout
from vg3s.ops.fps import farthest_point_sampling

F32, F64, BF16 = torch.float32, torch.float64, torch.bfloat16
CPU, CUDA, MPS = torch.device("cpu"), torch.device("cuda"), torch.device("mps")


def _resolve(device: torch.device, dtype: torch.dtype, **kwargs) -> str:
    return dispatch.resolve("op", device, dtype, (F32, F64), (F32,), **kwargs)


def test_the_rules_per_setting_device_and_dtype(monkeypatch: pytest.MonkeyPatch) -> None:
    assert BACKENDS == ("auto", "native", "torch") and get_kernel_backend() == "auto"
    monkeypatch.setattr(dispatch._S, "triton_error", "")  # as where triton imports (a CUDA machine)
    assert [_resolve(CPU, F32), _resolve(CPU, F64), _resolve(CPU, BF16)] == ["cpp", "cpp", "torch"]
    assert [_resolve(CUDA, F32), _resolve(CUDA, F64), _resolve(MPS, F32)] == ["triton", "torch", "torch"]
    assert _resolve(CPU, F32, cpp_limit="too many groups") == "torch"
    with kernel_backend("torch"):
        assert [_resolve(CPU, F32), _resolve(CUDA, F32)] == ["torch", "torch"]
    with kernel_backend("native"):
        assert [_resolve(CPU, F32), _resolve(CUDA, F32)] == ["cpp", "triton"]
        with pytest.raises(ContractError, match=r"op: kernels.backend=native, but the triton kernel takes float32, "
                                                r"not float64 \(inputs: torch.float64 on cuda\).*kernels.backend=auto"):
            _resolve(CUDA, F64)
        with pytest.raises(ContractError, match="no native kernels for mps tensors"):
            _resolve(MPS, F32)
        with pytest.raises(ContractError, match="op: kernels.backend=native, but too many groups"):
            _resolve(CPU, F32, cpp_limit="too many groups")
    assert get_kernel_backend() == "auto"  # restored


def test_a_missing_triton_falls_back_on_cuda_with_one_warning_or_raises_under_native(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dispatch._S, "triton_error", "No module named 'triton'")
    monkeypatch.setattr(dispatch._S, "warned", set())
    with pytest.warns(RuntimeWarning, match=r"Triton kernels are unavailable .*pip install vg3s\[gpu\]"):
        assert _resolve(CUDA, F32) == "torch"
    assert _resolve(CUDA, F32) == "torch"  # no second warning (pytest.warns above would not see it anyway)
    assert dispatch._S.warned == {"triton"}
    with kernel_backend("native"), pytest.raises(ContractError, match=r"pip install vg3s\[gpu\]"):
        _resolve(CUDA, F32)


def test_bad_values_and_the_process_wide_setter() -> None:
    with pytest.raises(ContractError, match="kernels.backend must be one of auto, native, torch, got 'compiled'"):
        set_kernel_backend("compiled")
    with pytest.raises(ContractError, match="forced_impl takes one of"), dispatch.forced_impl("cuda"):
        pass
    try:
        set_kernel_backend("torch")
        assert get_kernel_backend() == "torch"
        with kernel_backend("native"):
            assert get_kernel_backend() == "native"
        assert get_kernel_backend() == "torch"
    finally:
        set_kernel_backend("auto")
    with dispatch.forced_impl("cpp"):
        assert _resolve(CUDA, F32) == "cpp"  # tests only: whatever the device
        with pytest.raises(ContractError, match="the forced cpp kernel cannot take this call"):
            _resolve(CPU, BF16)


class _Ops(TorchDispatchMode):
    """Records the names of the ``vg3s::`` ops that reach the dispatcher."""

    def __init__(self) -> None:
        super().__init__()
        self.names: set[str] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.namespace == "vg3s":
            self.names.add(func.__name__.split(".")[0])
        return func(*args, **(kwargs or {}))


def _all_ops(device: torch.device) -> set[str]:
    """Runs every public op forward and backward on ``device``; returns the vg3s ops that ran."""
    g = torch.Generator().manual_seed(0)
    grid = VoxelGrid((-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), 0.5)
    gs = GaussianSet(*[t.to(device).requires_grad_() for t in (
        torch.rand(1, 8, 3, generator=g) * 3 - 1.5, 0.2 + 0.2 * torch.rand(1, 8, 3, generator=g),
        torch.randn(1, 8, 4, generator=g), torch.rand(1, 8, generator=g), torch.randn(1, 8, 17, generator=g))])
    levels = [torch.randn(1, 2, 8, 4, 6, generator=g).to(device).requires_grad_()]
    uv = torch.rand(1, 2, 5, 3, 2, generator=g).to(device).requires_grad_()
    pairs = Pairs.from_projection(uv, torch.ones(1, 2, 5, 3, dtype=torch.bool, device=device))
    w = torch.rand(30, 1, 2, generator=g).to(device).requires_grad_()
    vox = voxelize((torch.rand(1, 20, 3, generator=g) * 4).to(device), (0.0, 0.0, 0.0), 1.0, (4, 4, 4))
    conv = SubMConv3d(3, 4, 3).to(device)
    x = torch.randn(vox.num_sites, 3, generator=g).to(device).requires_grad_()
    with _Ops() as mode:
        loss = splat_occupancy(gs, grid).sum() + aggregate(levels, pairs, w, 5).sum()
        loss = loss + conv(x, build_rulebook(vox, 3)).sum() + dropout(x, 0.5).sum()
        loss.backward()
        farthest_point_sampling(gs.means.detach(), torch.tensor([8], device=device), 3)
    return mode.names


#: every declared custom op: _all_ops must run each of them
OPS = {k.name for op in declarations() for k in op.kernels}


def test_the_declarations_name_every_op_once() -> None:
    assert len(OPS) == sum(len(op.kernels) for op in declarations()) >= len(declarations())
    assert len({op.title for op in declarations()}) == len(declarations())


def test_auto_runs_the_cpp_custom_ops_on_cpu_and_torch_runs_none() -> None:
    if not cpu.available():
        pytest.fail(f"the C++ kernels did not build here: {cpu.library_error()}")
    with kernel_backend("auto"):
        assert _all_ops(CPU) == OPS
    with kernel_backend("torch"):
        assert _all_ops(CPU) == set()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here: the Triton-on-CUDA dispatch is "
                                                          "checked on a GPU machine (pytest -m gpu)")
def test_auto_runs_the_triton_custom_ops_on_cuda() -> None:
    assert dispatch.triton_error() == "", dispatch.triton_error()
    for backend in ("auto", "native"):
        with kernel_backend(backend):
            assert _all_ops(CUDA) == OPS
            assert _resolve(CUDA, F32) == "triton"
    with kernel_backend("torch"):
        assert _all_ops(CUDA) == set()


def test_the_cpp_implementations_refuse_tensors_they_would_misread() -> None:
    """The C++ kernels read raw pointers: a wrong dtype is a ContractError, not garbage."""
    from vg3s.ops import fps, spconv, splat

    j = 4
    f32 = [torch.rand(j, 3), torch.rand(j, 6), torch.rand(j), torch.rand(j, 17)]
    bounds = torch.zeros(j, 6, dtype=torch.int32)
    with pytest.raises(ContractError, match="splat: cinv must be a float32 CPU tensor, got float64"):
        splat._forward_op(f32[0], f32[1].double(), *f32[2:], bounds, [2, 2, 2], [0.0, 0.0, 0.0], 0.5, "cpp")
    with pytest.raises(ContractError, match="splat: bounds must be a int32 CPU tensor, got int64"):
        splat._forward_op(*f32, bounds.long(), [2, 2, 2], [0.0, 0.0, 0.0], 0.5, "cpp")
    rb = (torch.zeros(28, dtype=torch.int64), torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.int32))
    with pytest.raises(ContractError, match="submconv: in_rows must be a int64 CPU tensor, got int32"):
        spconv._submconv_op(torch.rand(3, 2), torch.rand(4, 2, 27), torch.rand(4), *rb, "cpp")
    with pytest.raises(ContractError, match="counts must be a int64 CPU tensor, got int32"):
        fps._fps_op(torch.rand(1, 5, 3), torch.tensor([5], dtype=torch.int32), 2, "cpp")
