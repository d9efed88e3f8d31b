"""The counter-based-mask dropout (``vg3s.ops.dropout``), every implementation (``impl``: torch / C++ / Triton):
PyTorch's dropout semantics, reproducible masks, double backward, the fallback; the Triton kernel's mask is the
C++ kernel's bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vg3s.interfaces import ContractError
from vg3s.ops import cpu, kernel_backend
from vg3s.ops import dropout as ops_dropout
from vg3s.ops.dropout import OP, Dropout, _dropout_op, dropout  # noqa: F401  (OP: what `impl` reads)

try:
    import triton
    import triton.language as tl
except ImportError:  # the Triton tests skip (the `tdropout` fixture)
    triton = None


def native_dropout(x: torch.Tensor, p: float) -> torch.Tensor:
    with kernel_backend("native"):
        return dropout(x, p)

DTYPES = [torch.float32, torch.float64, torch.bfloat16]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("p", [0.1, 0.5])
def test_drops_a_fraction_p_and_scales_the_rest(dtype: torch.dtype, p: float) -> None:
    torch.manual_seed(0)
    x = torch.rand(300, 1000, dtype=dtype) + 0.5  # never zero, so a zero in the output is a dropped element
    y = native_dropout(x, p)
    dropped = (y == 0).double().mean().item()
    n = x.numel()
    assert abs(dropped - p) < 5 * math.sqrt(p * (1 - p) / n)  # binomial: 5 standard deviations
    kept = y != 0
    cd = torch.float64 if dtype == torch.float64 else torch.float32  # the kernel's arithmetic, one rounding
    want = (x[kept].to(cd) * torch.tensor(1 / (1 - p), dtype=cd)).to(dtype)
    torch.testing.assert_close(y[kept], want, rtol=0, atol=0)
    # no structure: the drop rates of rows and of columns scatter like independent draws
    for dim, size in ((1, 1000), (0, 300)):
        rates = (y == 0).double().mean(dim)
        assert abs(rates.mean().item() - p) < 0.01 and rates.std().item() < 1.5 * math.sqrt(p * (1 - p) / size)


def test_backward_applies_the_forward_mask_and_scale() -> None:
    torch.manual_seed(1)
    x = torch.randn(64, 129, dtype=torch.float64, requires_grad=True)
    y = native_dropout(x, 0.3)
    g = torch.randn_like(y)
    y.backward(g)
    mask = (y != 0).double()
    torch.testing.assert_close(x.grad, g * mask / 0.7)
    # with its seed fixed the op is a fixed linear map, so gradcheck (and gradgradcheck) apply
    t = torch.randn(5, 7, dtype=torch.float64, requires_grad=True)
    seed = torch.tensor(12345)
    assert torch.autograd.gradcheck(lambda u: _dropout_op(u, 0.3, seed, "cpp"), (t,))
    assert torch.autograd.gradgradcheck(lambda u: _dropout_op(u, 0.3, seed, "cpp"), (t,))


def test_masks_follow_the_torch_seed_and_not_the_thread_count() -> None:
    x = torch.randn(1 << 18)
    torch.manual_seed(3)
    a = native_dropout(x, 0.2)
    b = native_dropout(x, 0.2)  # the next draw of the stream: another mask
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        torch.manual_seed(3)
        a1 = native_dropout(x, 0.2)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(a, a1)
    assert not torch.equal(a == 0, b == 0)


def test_identity_outside_training_and_at_p_zero_and_zeros_at_p_one() -> None:
    x = torch.randn(10, 10, requires_grad=True)
    assert dropout(x, 0.5, training=False) is x
    assert dropout(x, 0.0) is x
    assert torch.equal(dropout(x, 1.0), torch.zeros_like(x))
    m = Dropout(0.5).eval()
    assert m(x) is x
    with pytest.raises(ValueError, match=r"dropout probability must be in \[0, 1\], got 1.5"):
        dropout(x, 1.5)


def test_keeps_nan_like_the_mask_multiply_and_handles_strided_inputs() -> None:
    x = torch.randn(40, 60).t()  # non-contiguous
    x[0, :] = float("nan")
    torch.manual_seed(0)
    y = native_dropout(x, 0.5)
    assert y.shape == x.shape and torch.isnan(y[0]).all()  # NaN * 0 stays NaN, as in F.dropout
    torch.manual_seed(0)
    assert torch.equal(native_dropout(x.contiguous(), 0.5)[1:], y[1:])


def test_other_dtypes_and_a_missing_compiler_fall_back_to_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    x = torch.ones(1000, dtype=torch.float16)
    torch.manual_seed(0)
    want = F.dropout(x, 0.5, training=True)
    torch.manual_seed(0)
    assert torch.equal(dropout(x, 0.5), want)  # float16 has no C++ kernel: PyTorch's own dropout, same stream
    with pytest.raises(ContractError, match="dropout: kernels.backend=native, but the cpp kernel takes float32, "
                                            "float64, bfloat16, not float16"):
        native_dropout(x, 0.5)
    monkeypatch.setattr(cpu, "_STATE", cpu.KernelState())
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    monkeypatch.setenv("VG3S_CACHE_DIR", "/nonexistent-dir")
    x = torch.ones(1000)
    torch.manual_seed(0)
    want = F.dropout(x, 0.5, training=True)
    with pytest.warns(RuntimeWarning, match="dropout use their slower pure-PyTorch paths"):
        torch.manual_seed(0)
        assert torch.equal(Dropout(0.5)(x), want)
    with pytest.raises(ContractError, match="could not be built"):
        native_dropout(x, 0.5)


def test_is_an_nn_dropout() -> None:
    m = Dropout(0.1)
    assert isinstance(m, torch.nn.Dropout) and m.p == 0.1
    assert not list(m.parameters()) and not m.state_dict()


SEEDS = [0, 12345, 0xFFFFFFFF, 2**40 + 3, 2**63 - 7, 2**64 - 1]


def _mix32(x: np.ndarray) -> np.ndarray:
    x = x ^ (x >> np.uint32(16))
    x = x * np.uint32(0x7FEB352D)
    x = x ^ (x >> np.uint32(15))
    x = x * np.uint32(0x846CA68B)
    return x ^ (x >> np.uint32(16))


def _reference_bits(index: np.ndarray, seed: int) -> np.ndarray:
    """dropout_cpu.cpp's hash, written out in numpy: r = mix(mix(lo32(i) ^ k0) ^ k1)."""
    with np.errstate(over="ignore"):
        lo = (index & 0xFFFFFFFF).astype(np.uint32)
        hi = (index >> 32).astype(np.uint32)
        k1 = np.uint32(seed >> 32) ^ _mix32(hi + np.uint32(0x9E3779B9))
        return _mix32(_mix32(lo ^ np.uint32(seed & 0xFFFFFFFF)) ^ k1)


if triton is not None:
    from vg3s.ops.triton.dropout import keep_bits

    @triton.jit
    def _bits_kernel(index_ptr, out_ptr, n, seed_lo, seed_hi, BLOCK: tl.constexpr):
        offs = tl.arange(0, BLOCK)
        live = offs < n
        idx = tl.load(index_ptr + offs, mask=live, other=0)
        bits = keep_bits(idx, seed_lo.to(tl.uint32, bitcast=True), seed_hi.to(tl.uint32, bitcast=True))
        tl.store(out_ptr + offs, bits.to(tl.int64), mask=live)


@pytest.fixture
def tdropout():
    """The Triton launcher module (the interpreter's on CPU)."""
    pytest.importorskip("triton", reason="triton is not installed (pip install vg3s[gpu])")
    from vg3s.ops.triton import dropout

    return dropout


@pytest.mark.triton
@pytest.mark.gpu
def test_hash_bits_equal_the_cpp_formula_past_2_to_the_32(device: torch.device, tdropout) -> None:
    """Element indices past 2^32 (a 17 GB tensor) use the index's high word: checked on the hash itself."""
    index = np.array([0, 1, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**32 + 5, 3 * 2**40 + 17, 2**62 + 1], np.int64)
    t = torch.from_numpy(index).to(device)
    for seed in SEEDS:
        out = torch.empty_like(t)
        _bits_kernel[(1,)](t, out, len(index), tdropout._signed32(seed & 0xFFFFFFFF),
                           tdropout._signed32(seed >> 32), BLOCK=16)
        assert out.cpu().numpy().tolist() == _reference_bits(index, seed).astype(np.int64).tolist(), seed


_BITS = {torch.float32: torch.int32, torch.float64: torch.int64, torch.bfloat16: torch.int16}


@pytest.mark.triton
@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_mask_equals_the_cpp_kernel_bit_for_bit(device: torch.device, tdropout, dtype: torch.dtype) -> None:
    if cpu.load_library() is None:
        pytest.skip("the C++ CPU kernels did not build here (no C++ compiler): nothing to compare the mask with")
    x = torch.randn(3001, generator=torch.Generator().manual_seed(0)).to(dtype)
    x[5] = float("nan")
    for seed in SEEDS:
        for p in (0.1, 0.5, 0.93):
            got = tdropout.forward(x.to(device), p, seed).cpu()
            want = ops_dropout._cpp(x, p, seed)
            nan = want.isnan()  # NaN payloads may differ (GPUs canonicalise them); NaN-ness may not
            assert torch.equal(got.isnan(), nan)
            assert torch.equal(got[~nan].view(_BITS[dtype]), want[~nan].view(_BITS[dtype])), (seed, p)


@pytest.mark.triton
@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_triton_drops_a_fraction_p_scales_the_rest_and_the_backward_reuses_the_mask(device: torch.device, tdropout,
                                                                                     dtype: torch.dtype) -> None:
    p, seed = 0.3, 987654321
    x = (torch.rand(40, 500, generator=torch.Generator().manual_seed(1)) + 0.5).to(dtype).to(device)
    y = tdropout.forward(x, p, seed)
    assert y.shape == x.shape and y.dtype == dtype
    kept = y != 0
    rate = 1.0 - kept.double().mean().item()
    assert abs(rate - p) < 5 * math.sqrt(p * (1 - p) / x.numel())  # binomial: 5 standard deviations
    scale = torch.tensor(1 / (1 - p), dtype=torch.float32, device=device)  # the kernel's float32 scale, one rounding
    torch.testing.assert_close(y[kept], (x[kept].float() * scale).to(dtype), rtol=0, atol=0)
    g = torch.randn(x.shape, generator=torch.Generator().manual_seed(2)).to(dtype).to(device)
    gx = tdropout.backward(g, p, seed)
    torch.testing.assert_close(gx, (g.float() * (kept * scale)).to(dtype), rtol=0, atol=0)
    assert not torch.equal(tdropout.forward(x, p, seed + 1) != 0, kept)  # another seed, another mask


@pytest.mark.impls("cpp", "triton", dtype=torch.float64)
def test_the_custom_op_path_draws_the_seed_from_torch_and_double_backward_works(impl) -> None:
    x = torch.randn(700, dtype=torch.float64, device=impl.device, requires_grad=True)
    with impl.run():
        torch.manual_seed(5)
        y = ops_dropout.dropout(x, 0.4)
        torch.manual_seed(5)
        seed = torch.randint(0, 2**63 - 1, (), dtype=torch.int64)
        (gx,) = torch.autograd.grad(y, x, torch.ones_like(y))
    kernel = OP.kernels[0].cpp if impl.name == "cpp" else OP.kernels[0].triton
    assert torch.equal(y, kernel(x.detach(), 0.4, seed))  # the mask of the seed torch drew
    assert torch.equal(gx != 0, y != 0)
    t = torch.randn(6, dtype=torch.float64, device=impl.device, requires_grad=True)
    assert torch.autograd.gradgradcheck(lambda u: _dropout_op(u, 0.4, seed, impl.name), (t,))


@pytest.mark.triton
@pytest.mark.gpu
def test_the_dispatcher_s_triton_dtypes_are_the_kernel_s(tdropout) -> None:
    assert tdropout.DTYPES == ops_dropout.TRITON_DTYPES  # the dispatcher's table is the kernel's


@pytest.mark.triton
@pytest.mark.gpu
def test_the_triton_launcher_takes_strided_input_and_refuses_bad_arguments(device: torch.device, tdropout) -> None:
    x = torch.randn(30, 20, device=device).t()
    assert torch.equal(tdropout.forward(x, 0.5, 7), tdropout.forward(x.contiguous(), 0.5, 7))
    assert tdropout.forward(x[:0], 0.5, 7).shape == (0, 30)
    with pytest.raises(ContractError, match=r"p must be in \[0, 1\)"):
        tdropout.forward(x, 1.0, 7)
    with pytest.raises(ContractError, match="seed must be in"):
        tdropout.forward(x, 0.5, -1)
    with pytest.raises(ContractError, match="x must be"):
        tdropout.forward(x.long(), 0.5, 7)
