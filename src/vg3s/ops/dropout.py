"""Dropout with a counter-based mask: the custom op ``vg3s::dropout`` (C++ on CPU, Triton on CUDA).

PyTorch's CPU dropout draws its mask with ``bernoulli_``, ~7 ns per element on a 2-core machine: at the
paper scale the decoder's and TATR's FFN dropouts see ~270 M elements per training step, about 2 s of the
step in mask drawing alone. The native kernels hash each element's flat index with a 64-bit seed
(``csrc/dropout_cpu.cpp``; :mod:`vg3s.ops.triton.dropout` computes the same bits, so a seed gives the same
mask on CPU and CUDA) and apply the mask and the ``1 / (1 - p)`` scale in one pass. The seed is drawn
from PyTorch's default CPU generator (so ``torch.manual_seed`` and the checkpointed RNG state fix every
mask) and passed to the op as a CPU int64 tensor: no host synchronisation on CUDA, and a graph input
rather than a constant under ``torch.compile``. The backward is the same op with the same seed on the
gradient (dropout is linear), so double backward works as with ``nn.Dropout``.

Dispatch (:mod:`vg3s.ops.dispatch`): C++ for float32 / float64 / bfloat16 CPU tensors, Triton for
float32 / float64 / bfloat16 / float16 CUDA tensors, else (or with ``kernels.backend=torch``)
:func:`torch.nn.functional.dropout`. The paths give the same distribution (each element dropped
independently with probability ``p``, survivors scaled by ``1 / (1 - p)``; the native threshold is ``p``
rounded to 2^-32) but the PyTorch path's masks are not the native ones.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .abi import CFunction, call
from .decl import Kernel, OpDecl, register
from .dispatch import resolve, triton_module

__all__ = ["Dropout", "dropout", "OP", "threshold", "CPP_DTYPES", "TRITON_DTYPES"]

#: dtypes of the C++ kernel (bfloat16 computed in float32, rounded once)
CPP_DTYPES = (torch.float32, torch.float64, torch.bfloat16)
#: dtypes of the Triton kernel (bfloat16 / float16 computed in float32)
TRITON_DTYPES = (torch.float32, torch.float64, torch.bfloat16, torch.float16)


def threshold(p: float) -> int:
    """The kernels' 32-bit drop threshold ``round(p * 2^32)``: an element is dropped when its hash is below it."""
    return min(round(p * 2**32), 2**32 - 1)


_C_DROPOUT = CFunction("vg3s_dropout", "const T* x, T* y, int64_t n, uint64_t seed, uint32_t threshold, double scale, "
                       "int nthreads", CPP_DTYPES)


def _cpp(x: Tensor, p: float, seed: int) -> Tensor:
    """``x * mask(seed) / (1 - p)`` for any shape (one flat pass over a contiguous copy; contiguous result)."""
    x = x.contiguous()
    out = torch.empty_like(x)
    call(_C_DROPOUT, "dropout", x.dtype, x=x, y=out, n=x.numel(), seed=seed, threshold=threshold(p),
         scale=1.0 / (1.0 - p))
    return out


def _cpp_forward(x: Tensor, p: float, seed: Tensor) -> Tensor:
    return _cpp(x, p, int(seed))


def _triton_forward(x: Tensor, p: float, seed: Tensor) -> Tensor:
    return triton_module("dropout").forward(x, p, int(seed))  # the seed lives on the CPU: no synchronisation


def _dropout_fake(x: Tensor, p: float, seed: Tensor, impl: str) -> Tensor:
    return x.new_empty(x.shape)


def _dropout_setup(ctx, inputs: tuple, output: Tensor) -> None:
    _, ctx.p, seed, ctx.impl = inputs
    ctx.save_for_backward(seed)


def _dropout_backward(ctx, grad: Tensor):
    (seed,) = ctx.saved_tensors
    return _dropout_op(grad, ctx.p, seed, ctx.impl), None, None, None  # the forward's mask and scale


#: ``x [...]`` -> ``x * mask(seed) / (1 - p)`` (contiguous); ``seed`` a CPU int64 scalar tensor, ``p < 1``; its
#: backward is itself (the same seed)
_KERNEL = Kernel("dropout", "(Tensor x, float p, Tensor seed, str impl) -> Tensor", _cpp_forward, _triton_forward,
                 _dropout_fake, _dropout_setup, _dropout_backward)


def _reference(x: Tensor, p: float) -> Tensor:
    return F.dropout(x, p, training=True)


OP = OpDecl("dropout", "dropout", _reference, CPP_DTYPES, TRITON_DTYPES, (_C_DROPOUT,), (_KERNEL,))
(_dropout_op,) = register(OP)


def dropout(x: Tensor, p: float, training: bool = True) -> Tensor:
    """Zero each element of ``x`` with probability ``p`` and scale the rest by ``1 / (1 - p)`` (training only)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"dropout probability must be in [0, 1], got {p!r}")
    if not training or p == 0.0:
        return x
    impl = resolve(OP.title, x.device, x.dtype, OP.cpp_dtypes, OP.triton_dtypes)
    if impl == "torch" or p == 1.0:
        return OP.reference(x, p)
    seed = torch.randint(0, 2**63 - 1, (), dtype=torch.int64)  # the default CPU generator's stream
    return _dropout_op(x, p, seed, impl)


class Dropout(nn.Dropout):
    """``nn.Dropout`` (same ``p``, same train / eval behaviour, no parameters) running :func:`dropout`."""

    def forward(self, x: Tensor) -> Tensor:
        return dropout(x, self.p, self.training)
