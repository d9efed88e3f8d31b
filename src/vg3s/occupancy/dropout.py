"""Dropout whose CPU mask comes from a compiled counter-based generator (``csrc/dropout_cpu.cpp``).

PyTorch's CPU dropout draws its mask with ``bernoulli_``, ~7 ns per element on this 2-core machine:
at the paper scale the decoder's and TATR's FFN dropouts see ~270 M elements per training step, about
2 s of the step in mask drawing alone. The compiled kernel hashes each element's index with a seed
drawn from PyTorch's default generator (so ``torch.manual_seed`` and the checkpointed RNG state still
fix every mask) and applies the mask and the ``1 / (1 - p)`` scale in the same pass; the backward
recomputes the mask from the seed instead of saving it. Measured in ``benchmarks/bench_decoder.py``.

The two backends give the same distribution (each element dropped independently with probability
``p``, survivors scaled by ``1 / (1 - p)``; the compiled threshold is ``p`` rounded to 2^-32) but not
the same masks. ``backend`` is one of :data:`~vg3s.occupancy.kernels.BACKENDS`: ``"auto"`` takes the
kernel for float32 / float64 / bfloat16 CPU tensors when the library builds, and
:func:`torch.nn.functional.dropout` otherwise (other devices and dtypes, no compiler).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .kernels import load_library, use_compiled

__all__ = ["Dropout", "dropout"]

_SUFFIX = {torch.float32: "f32", torch.float64: "f64", torch.bfloat16: "bf16"}


def _masked(x: Tensor, p: float, seed: int) -> Tensor:
    """``x * mask(seed) / (1 - p)`` for any shape (one flat pass over a contiguous copy; contiguous result)."""
    x = x.contiguous()
    out = torch.empty_like(x)
    threshold = min(round(p * 2**32), 2**32 - 1)
    getattr(load_library(), f"vg3s_dropout_{_SUFFIX[x.dtype]}")(
        x.data_ptr(), out.data_ptr(), x.numel(), seed, threshold, 1.0 / (1.0 - p), torch.get_num_threads())
    return out


class _CompiledDropout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, p: float, seed: int) -> Tensor:
        ctx.p, ctx.seed = p, seed
        return _masked(x, p, seed)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        # dropout is linear: the input gradient is the same mask and scale applied to grad_out (as this
        # Function again, so double backward works like nn.Dropout's)
        return _CompiledDropout.apply(grad_out, ctx.p, ctx.seed), None, None


def dropout(x: Tensor, p: float, training: bool = True, backend: str = "auto") -> Tensor:
    """Zero each element of ``x`` with probability ``p`` and scale the rest by ``1 / (1 - p)`` (training only)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"dropout probability must be in [0, 1], got {p!r}")
    if not training or p == 0.0:
        return x
    if use_compiled(backend, x.device, "Dropout") and p < 1.0 and x.dtype in _SUFFIX:
        seed = int(torch.randint(0, 2**63 - 1, (1,), dtype=torch.int64))  # the default generator's stream
        return _CompiledDropout.apply(x, p, seed)
    return F.dropout(x, p, training=True)


class Dropout(nn.Dropout):
    """``nn.Dropout`` (same ``p``, same train / eval behaviour, no parameters) running :func:`dropout`."""

    def __init__(self, p: float = 0.5, backend: str = "auto") -> None:
        super().__init__(p)
        self.backend = backend

    def forward(self, x: Tensor) -> Tensor:
        return dropout(x, self.p, self.training, self.backend)

    def extra_repr(self) -> str:
        return f"p={self.p}, backend={self.backend!r}"
