"""Sub-manifold sparse convolution over a rulebook: the custom op ``vg3s::submconv`` and its reference.

``out[o] = bias + sum over the rulebook pairs (o, i) of offset k of x[i] @ W[k]``, with the pairs grouped
by kernel offset (``start[k] .. start[k + 1]``) and sorted by output row within one
(:func:`vg3s.occupancy.sparse_conv.build_rulebook`). The input gradient is the same sum on ``grad_out``
with ``W[K - 1 - k]^T`` (a sub-manifold rulebook is symmetric), the weight gradient
``G[k] = sum x[i]^T grad_out[o]``.

Dispatch (:mod:`vg3s.ops.dispatch`): ``csrc/spconv_cpu.cpp`` for float32 / float64 CPU tensors and
:mod:`vg3s.ops.triton.spconv` for float32 CUDA tensors (neither stores the gathered ``[pairs, C]``
matrices; the backward saves only ``x``), else the PyTorch reference: one gather, ``k^3`` matmuls on
the matched pairs and one ``index_add_`` (its split by offset reads the pair counts on the host: a
synchronisation on CUDA, on that fallback path only).
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import cpu
from .dispatch import resolve, triton_module

__all__ = ["submconv", "CPP_DTYPES", "TRITON_DTYPES"]

CPP_DTYPES = (torch.float32, torch.float64)
TRITON_DTYPES = (torch.float32,)


def _cpp_apply(x: Tensor, kernels: Tensor, out: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor) -> None:
    """``out[o] += x[i] @ kernels[k]`` over the rulebook, in place (contiguous CPU tensors of one dtype)."""
    cpu.require("submconv", x.dtype, x=x, kernels=kernels, out=out)
    cpu.require("submconv", torch.int64, start=start, out_rows=out_rows, in_rows=in_rows)
    k, cin, cout = kernels.shape
    getattr(cpu.load_library(), f"vg3s_spconv_apply_{cpu.dtype_suffix(x)}")(
        x.shape[0], cin, cout, k, start.data_ptr(), out_rows.data_ptr(), in_rows.data_ptr(), x.data_ptr(),
        kernels.data_ptr(), out.data_ptr(), torch.get_num_threads())


#: :func:`_cpp_pack` modes: conv weight -> ``W[k]`` ``[K, C_in, C_out]``; conv weight -> ``W[K - 1 - k]^T``
#: ``[K, C_out, C_in]``; ``[K, C_in, C_out]`` weight gradient -> the conv layout ``[C_out, C_in, K]``
PACK_KERNELS, PACK_FLIPPED, UNPACK_GRAD = 0, 1, 2


def _cpp_pack(w: Tensor, mode: int, cout: int, cin: int) -> Tensor:
    """The weight (or its gradient) in another layout, by the C++ tiled copy (see the constants above)."""
    cpu.require("submconv", w.dtype, weight=w)
    w = w.contiguous()
    k = w.numel() // (cout * cin)
    shape = {PACK_KERNELS: (k, cin, cout), PACK_FLIPPED: (k, cout, cin), UNPACK_GRAD: (cout, cin, k)}[mode]
    out = w.new_empty(shape)
    getattr(cpu.load_library(), f"vg3s_spconv_pack_{cpu.dtype_suffix(w)}")(cout, cin, k, mode, w.data_ptr(),
                                                                             out.data_ptr())
    return out


def _per_offset(weight: Tensor) -> Tensor:
    """``[C_out, C_in, K]`` conv-layout weight -> ``[K, C_in, C_out]`` per-offset matrices (torch; any device)."""
    return weight.permute(2, 1, 0).contiguous()


@torch.library.custom_op("vg3s::submconv", mutates_args=(), device_types="cpu")
def _submconv_op(x: Tensor, weight: Tensor, bias: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor,
                 impl: str) -> Tensor:
    """``x [N, C_in]``, ``weight [C_out, C_in, K]`` (``nn.Conv3d``'s layout, kernel flattened), ``bias [C_out]``,
    rulebook ``start [K + 1]``, ``out_rows / in_rows [M]`` int64 -> ``[N, C_out]``. CPU: the C++ kernel
    (``impl="triton"``: Triton under the interpreter, for tests)."""
    if impl == "triton":
        return triton_module("spconv").forward(x, _per_offset(weight), bias, start, out_rows, in_rows)
    cout, cin = weight.shape[:2]
    out = bias.to(x.dtype).expand(x.shape[0], cout).contiguous()
    _cpp_apply(x.contiguous(), _cpp_pack(weight, PACK_KERNELS, cout, cin), out, start.contiguous(),
               out_rows.contiguous(), in_rows.contiguous())
    return out


@_submconv_op.register_kernel("cuda")
def _submconv_cuda(x: Tensor, weight: Tensor, bias: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor,
                   impl: str) -> Tensor:
    return triton_module("spconv").forward(x, _per_offset(weight), bias, start, out_rows, in_rows)


@_submconv_op.register_fake
def _submconv_fake(x: Tensor, weight: Tensor, bias: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor,
                   impl: str) -> Tensor:
    return x.new_empty(x.shape[0], weight.shape[0])


def _triton_backward(x: Tensor, weight: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor,
                     grad_out: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    g_x, g_k, g_b = triton_module("spconv").backward(x, _per_offset(weight), start, out_rows, in_rows, grad_out)
    return g_x, g_k.permute(2, 1, 0).contiguous(), g_b


@torch.library.custom_op("vg3s::submconv_backward", mutates_args=(), device_types="cpu")
def _submconv_backward_op(x: Tensor, weight: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor,
                          grad_out: Tensor, impl: str) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients of :func:`_submconv_op`: ``(g_x [N, C_in], g_weight [C_out, C_in, K], g_bias [C_out])``."""
    if impl == "triton":
        return _triton_backward(x, weight, start, out_rows, in_rows, grad_out)
    x, start, out_rows, in_rows = x.contiguous(), start.contiguous(), out_rows.contiguous(), in_rows.contiguous()
    go = grad_out.to(x.dtype).contiguous()
    cout, cin, k = weight.shape
    g_x = torch.zeros_like(x)
    _cpp_apply(go, _cpp_pack(weight, PACK_FLIPPED, cout, cin), g_x, start, out_rows, in_rows)
    g_k = weight.new_empty(k, cin, cout)
    getattr(cpu.load_library(), f"vg3s_spconv_weight_grad_{cpu.dtype_suffix(x)}")(
        cin, cout, k, start.data_ptr(), out_rows.data_ptr(), in_rows.data_ptr(), x.data_ptr(), go.data_ptr(),
        g_k.data_ptr(), torch.get_num_threads())
    return g_x, _cpp_pack(g_k, UNPACK_GRAD, cout, cin), go.sum(0)


@_submconv_backward_op.register_kernel("cuda")
def _submconv_backward_cuda(x: Tensor, weight: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor,
                            grad_out: Tensor, impl: str) -> tuple[Tensor, Tensor, Tensor]:
    return _triton_backward(x, weight, start, out_rows, in_rows, grad_out)


@_submconv_backward_op.register_fake
def _submconv_backward_fake(x: Tensor, weight: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor,
                            grad_out: Tensor, impl: str) -> tuple[Tensor, Tensor, Tensor]:
    return x.new_empty(x.shape), weight.new_empty(weight.shape), x.new_empty(weight.shape[0])


def _submconv_setup(ctx, inputs: tuple, output: Tensor) -> None:
    x, weight, _, start, out_rows, in_rows, ctx.impl = inputs
    ctx.save_for_backward(x, weight, start, out_rows, in_rows)


def _submconv_backward(ctx, grad: Tensor):
    g_x, g_k, g_b = _submconv_backward_op(*ctx.saved_tensors, grad.contiguous(), ctx.impl)
    return g_x, g_k, g_b, None, None, None, None


_submconv_op.register_autograd(_submconv_backward, setup_context=_submconv_setup)


def submconv(x: Tensor, weight: Tensor, bias: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor) -> Tensor:
    """Sub-manifold convolution of site features: ``[N, C_in]`` -> ``[N, C_out]``, differentiable in all three.

    Args:
        x: ``[N, C_in]``, the dtype of ``weight``.
        weight: ``[C_out, C_in, k, k, k]`` (``nn.Conv3d``'s layout); bias ``[C_out]``.
        start: ``[k^3 + 1]`` int64 first pair of each kernel offset (on ``x``'s device).
        out_rows, in_rows: ``[M]`` int64 pairs, grouped by offset (see the module docstring).
    """
    impl = resolve("submconv", x.device, x.dtype, CPP_DTYPES, TRITON_DTYPES)
    if impl != "torch":  # the conv layout as it is (a view): each kernel packs it as it needs
        return _submconv_op(x.contiguous(), weight.flatten(2), bias, start, out_rows, in_rows, impl)
    kernels = _per_offset(weight.flatten(2))  # [k^3, C_in, C_out]
    # unbind (not kernels[o]) so the backward stacks the k^3 kernel grads in one op
    gathered = x[in_rows].split(start.diff().tolist())
    parts = [xs @ w for xs, w in zip(gathered, kernels.unbind(0)) if xs.shape[0] > 0]
    out = bias.expand(x.shape[0], -1).clone()
    return out.index_add_(0, out_rows, torch.cat(parts)) if parts else out
