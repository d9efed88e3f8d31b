"""Feed-forward layers of the DINOv2 / DINOv3 / VGGT transformer blocks.

Attribute names follow the official checkpoints: ``fc1`` / ``fc2`` for the GELU MLP,
``w12`` / ``w3`` for DINOv2's fused SwiGLU (ViT-g) and ``w1`` / ``w2`` / ``w3`` for DINOv3's
SwiGLU (the ``plus`` and 7B variants). Every projection goes through
:func:`~vg3s.vfm.layers.linear.linear_act`, which fuses bias and activation for frozen bf16 VFMs.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.vfm.layers.linear import linear_act

__all__ = ["Mlp", "SwiGLUFFN", "make_ffn", "FFN_KINDS"]


class Mlp(nn.Module):
    """``fc2(GELU(fc1(x)))``: ``[..., D] -> [..., D]`` with ``hidden`` units."""

    def __init__(self, dim: int, hidden: int, bias: bool = True) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden, bias=bias)
        self.fc2 = nn.Linear(hidden, dim, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        # one fused pass (bias + GELU) for frozen bf16 VFMs; an in-place GELU without a graph otherwise
        return linear_act(self.fc2, linear_act(self.fc1, x, "gelu"))


class SwiGLUFFN(nn.Module):
    """``w3(SiLU(x W1) * x W2)`` with ``2/3 * hidden`` units rounded up to ``align_to``.

    Both official rounding rules reduce to this: DINOv2's ``SwiGLUFFNFused`` uses
    ``(int(h * 2/3) + 7) // 8 * 8`` and DINOv3's ``SwiGLUFFN`` ``d + (-d % align_to)`` with
    ``d = int(h * 2/3)``. ``fused=True`` stores the two input projections as one ``w12``
    matrix (DINOv2 layout), otherwise as ``w1`` and ``w2`` (DINOv3 layout).
    """

    def __init__(self, dim: int, hidden: int, bias: bool = True, align_to: int = 8, fused: bool = False) -> None:
        super().__init__()
        d = int(hidden * 2 / 3)
        d += -d % align_to
        self.fused = fused
        if fused:
            self.w12 = nn.Linear(dim, 2 * d, bias=bias)
        else:
            self.w1 = nn.Linear(dim, d, bias=bias)
            self.w2 = nn.Linear(dim, d, bias=bias)
        self.w3 = nn.Linear(d, dim, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        if self.fused:
            x1, x2 = linear_act(self.w12, x).chunk(2, dim=-1)
            x1 = F.silu(x1)
        else:
            x1, x2 = linear_act(self.w1, x, "silu"), linear_act(self.w2, x)
        return linear_act(self.w3, x1 * x2)


#: FFN names as the official configs spell them
FFN_KINDS = ("mlp", "swiglufused", "swiglu", "swiglu64")


def make_ffn(kind: str, dim: int, ratio: float, bias: bool = True) -> nn.Module:
    """The FFN named ``kind`` (one of :data:`FFN_KINDS`) with ``int(dim * ratio)`` hidden units."""
    hidden = int(dim * ratio)
    if kind == "mlp":
        return Mlp(dim, hidden, bias)
    if kind == "swiglufused":
        return SwiGLUFFN(dim, hidden, bias, fused=True)
    if kind == "swiglu":
        return SwiGLUFFN(dim, hidden, bias)
    if kind == "swiglu64":
        return SwiGLUFFN(dim, hidden, bias, align_to=64)
    raise ValueError(f"unknown FFN kind {kind!r}; choose one of {FFN_KINDS}")
