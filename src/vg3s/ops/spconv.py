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

from typing import Any

import torch
from torch import Tensor

from .abi import FLOATS, CFunction, call
from .decl import Kernel, OpDecl, register
from .dispatch import resolve, triton_module

__all__ = ["submconv", "OP", "CPP_DTYPES", "TRITON_DTYPES"]

CPP_DTYPES = FLOATS
TRITON_DTYPES = (torch.float32,)


_C_APPLY = CFunction("vg3s_spconv_apply", "int64_t rows, int cin, int cout, int K, const int64_t* start, "
                     "const int64_t* out_rows, const int64_t* in_rows, const T* x, const T* w, T* out, int nthreads",
                     FLOATS)
_C_WEIGHT_GRAD = CFunction("vg3s_spconv_weight_grad", "int cin, int cout, int K, const int64_t* start, "
                           "const int64_t* out_rows, const int64_t* in_rows, const T* x, const T* grad_out, "
                           "T* grad_w, int nthreads", FLOATS)
_C_PACK = CFunction("vg3s_spconv_pack", "int cout, int cin, int K, int mode, const T* w, T* dst", FLOATS)


def _cpp_apply(x: Tensor, kernels: Tensor, out: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor) -> None:
    """``out[o] += x[i] @ kernels[k]`` over the rulebook, in place (contiguous CPU tensors of one dtype)."""
    k, cin, cout = kernels.shape
    call(_C_APPLY, "submconv", x.dtype, rows=x.shape[0], cin=cin, cout=cout, K=k, start=start, out_rows=out_rows,
         in_rows=in_rows, x=x, w=kernels, out=out)


#: :func:`_cpp_pack` modes: conv weight -> ``W[k]`` ``[K, C_in, C_out]``; conv weight -> ``W[K - 1 - k]^T``
#: ``[K, C_out, C_in]``; ``[K, C_in, C_out]`` weight gradient -> the conv layout ``[C_out, C_in, K]``
PACK_KERNELS, PACK_FLIPPED, UNPACK_GRAD = 0, 1, 2


def _cpp_pack(w: Tensor, mode: int, cout: int, cin: int) -> Tensor:
    """The weight (or its gradient) in another layout, by the C++ tiled copy (see the constants above)."""
    w = w.contiguous()
    k = w.numel() // (cout * cin)
    shape = {PACK_KERNELS: (k, cin, cout), PACK_FLIPPED: (k, cout, cin), UNPACK_GRAD: (cout, cin, k)}[mode]
    out = w.new_empty(shape)
    call(_C_PACK, "submconv", w.dtype, cout=cout, cin=cin, K=k, mode=mode, w=w, dst=out)
    return out


def _per_offset(weight: Tensor) -> Tensor:
    """``[C_out, C_in, K]`` conv-layout weight -> ``[K, C_in, C_out]`` per-offset matrices (torch; any device)."""
    return weight.permute(2, 1, 0).contiguous()


def _cpp_forward(x: Tensor, weight: Tensor, bias: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor) -> Tensor:
    cout, cin = weight.shape[:2]
    out = bias.to(x.dtype).expand(x.shape[0], cout).contiguous()
    _cpp_apply(x.contiguous(), _cpp_pack(weight, PACK_KERNELS, cout, cin), out, start.contiguous(),
               out_rows.contiguous(), in_rows.contiguous())
    return out


def _triton_forward(x: Tensor, weight: Tensor, bias: Tensor, start: Tensor, out_rows: Tensor,
                    in_rows: Tensor) -> Tensor:
    return triton_module("spconv").forward(x, _per_offset(weight), bias, start, out_rows, in_rows)


def _cpp_backward(x: Tensor, weight: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor,
                  grad_out: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    x, start, out_rows, in_rows = x.contiguous(), start.contiguous(), out_rows.contiguous(), in_rows.contiguous()
    go = grad_out.to(x.dtype).contiguous()
    cout, cin, k = weight.shape
    g_x = torch.zeros_like(x)
    _cpp_apply(go, _cpp_pack(weight, PACK_FLIPPED, cout, cin), g_x, start, out_rows, in_rows)
    g_k = weight.new_empty(k, cin, cout)
    call(_C_WEIGHT_GRAD, "submconv", x.dtype, cin=cin, cout=cout, K=k, start=start, out_rows=out_rows,
         in_rows=in_rows, x=x, grad_out=go, grad_w=g_k)
    return g_x, _cpp_pack(g_k, UNPACK_GRAD, cout, cin), go.sum(0)


def _triton_backward(x: Tensor, weight: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor,
                     grad_out: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    g_x, g_k, g_b = triton_module("spconv").backward(x, _per_offset(weight), start, out_rows, in_rows, grad_out)
    return g_x, g_k.permute(2, 1, 0).contiguous(), g_b


def _submconv_fake(x: Tensor, weight: Tensor, *rest: Any) -> Tensor:
    return x.new_empty(x.shape[0], weight.shape[0])


def _submconv_backward_fake(x: Tensor, weight: Tensor, *rest: Any) -> tuple[Tensor, Tensor, Tensor]:
    return x.new_empty(x.shape), weight.new_empty(weight.shape), x.new_empty(weight.shape[0])


def _submconv_setup(ctx, inputs: tuple, output: Tensor) -> None:
    x, weight, _, start, out_rows, in_rows, ctx.impl = inputs
    ctx.save_for_backward(x, weight, start, out_rows, in_rows)


def _submconv_backward(ctx, grad: Tensor):
    g_x, g_k, g_b = _submconv_backward_op(*ctx.saved_tensors, grad.contiguous(), ctx.impl)
    return g_x, g_k, g_b, None, None, None, None


_RULES = "Tensor start, Tensor out_rows, Tensor in_rows"
#: forward: ``x [N, C_in]``, ``weight [C_out, C_in, K]`` (``nn.Conv3d``'s layout, kernel flattened), ``bias
#: [C_out]``, rulebook ``start [K + 1]``, ``out_rows / in_rows [M]`` int64 -> ``[N, C_out]``; backward:
#: ``(g_x [N, C_in], g_weight [C_out, C_in, K], g_bias [C_out])``
_FORWARD = Kernel("submconv", f"(Tensor x, Tensor weight, Tensor bias, {_RULES}, str impl) -> Tensor", _cpp_forward,
                  _triton_forward, _submconv_fake, _submconv_setup, _submconv_backward)
_BACKWARD = Kernel("submconv_backward", f"(Tensor x, Tensor weight, {_RULES}, Tensor grad_out, str impl) -> "
                   "(Tensor, Tensor, Tensor)", _cpp_backward, _triton_backward, _submconv_backward_fake)


def _reference(x: Tensor, weight: Tensor, bias: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor) -> Tensor:
    """The PyTorch path of :func:`submconv` (any device and float dtype)."""
    kernels = _per_offset(weight.flatten(2))  # [k^3, C_in, C_out]
    # unbind (not kernels[o]) so the backward stacks the k^3 kernel grads in one op
    gathered = x[in_rows].split(start.diff().tolist())
    parts = [xs @ w for xs, w in zip(gathered, kernels.unbind(0)) if xs.shape[0] > 0]
    out = bias.expand(x.shape[0], -1).clone()
    return out.index_add_(0, out_rows, torch.cat(parts)) if parts else out


OP = OpDecl("spconv", "submconv", _reference, CPP_DTYPES, TRITON_DTYPES, (_C_APPLY, _C_WEIGHT_GRAD, _C_PACK),
            (_FORWARD, _BACKWARD))
_submconv_op, _submconv_backward_op = register(OP)


def submconv(x: Tensor, weight: Tensor, bias: Tensor, start: Tensor, out_rows: Tensor, in_rows: Tensor) -> Tensor:
    """Sub-manifold convolution of site features: ``[N, C_in]`` -> ``[N, C_out]``, differentiable in all three.

    Args:
        x: ``[N, C_in]``, the dtype of ``weight``.
        weight: ``[C_out, C_in, k, k, k]`` (``nn.Conv3d``'s layout); bias ``[C_out]``.
        start: ``[k^3 + 1]`` int64 first pair of each kernel offset (on ``x``'s device).
        out_rows, in_rows: ``[M]`` int64 pairs, grouped by offset (see the module docstring).
    """
    impl = resolve(OP.title, x.device, x.dtype, OP.cpp_dtypes, OP.triton_dtypes)
    if impl == "torch":
        return OP.reference(x, weight, bias, start, out_rows, in_rows)
    # the conv layout as it is (a view): each kernel packs it as it needs
    return _submconv_op(x.contiguous(), weight.flatten(2), bias, start, out_rows, in_rows, impl)
