"""Rotary position embeddings of VGGT / DVGT (integer 2D grid) and DINOv3 (normalised coordinates).

Both produce a per-token table ``(sin, cos)`` of shape ``[N, C, D_head / (2C)]`` for a whole
token sequence (special tokens included: rows ``sin = 0, cos = 1`` leave them unrotated), and
both are applied by :func:`apply_rope`: the head dimension is split into ``C`` chunks and each
chunk is rotated half against half, ``x * cos + rotate_half(x) * sin`` with the angles of a
chunk repeated over its two halves (which is why the tables store one half).

* VGGT (``vggt/layers/rope.py``, ``RotaryPositionEmbedding2D``): ``C = 2``; the first chunk is
  rotated by the patch row ``y``, the second by the column ``x``; positions are integers
  shifted by one so that the special tokens sit at ``(0, 0)``; ``inv_freq = 1 / f^(2i / (D/2))``
  with ``f = 100``. It has no parameters.
* DINOv3 (``dinov3/layers/rope_position_encoding.py``, ``RopePositionEmbedding``): ``C = 1``;
  patch-centre coordinates ``(i + 0.5) / h`` mapped to ``[-1, 1]`` ("separate" normalisation),
  ``angles = 2 pi coord / period`` with ``periods = base^(2k / (D/2))`` (a persistent buffer,
  part of the official state dict), laid out ``[y-angles, x-angles]`` (and tiled twice). The
  special tokens are not rotated. The training-only coordinate augmentations are not
  implemented (the VFM is frozen).

Tables are computed in float32 and the rotation runs in the dtype of ``x`` (bf16 under the
frozen bf16 path, as the official VGGT code does under CPU autocast, but from float32 angles).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["apply_rope", "VGGTRope2D", "DINOv3Rope", "RopeTable"]

RopeTable = tuple[Tensor, Tensor]


def apply_rope(x: Tensor, rope: RopeTable) -> Tensor:
    """Rotate ``x [..., N, D_head]`` by the table ``(sin, cos)``, each ``[N, C, D_head / (2C)]``."""
    sin, cos = (t.to(x.dtype) for t in rope)
    chunks = (sin.shape[-2], 2, sin.shape[-1])
    x1, x2 = x.unflatten(-1, chunks).unbind(-2)  # the two halves of every chunk
    if torch.is_grad_enabled() and x.requires_grad:
        return torch.stack((x1 * cos - x2 * sin, x2 * cos + x1 * sin), dim=-2).flatten(-3)
    # no graph (the frozen VFMs): both halves written straight into the output, four passes instead of
    # four products, two sums and the stack's copy (~0.3 s of a VGGT-1B forward at the paper input);
    # addcmul rounds once where product-then-sum rounds twice, so in bf16 the paths differ by ~1 ulp
    out = torch.empty(x.shape, dtype=x.dtype, device=x.device)
    o1, o2 = out.unflatten(-1, chunks).unbind(-2)
    torch.mul(x1, cos, out=o1).addcmul_(x2, sin, value=-1.0)
    torch.mul(x2, cos, out=o2).addcmul_(x1, sin)
    return out


def _with_identity_prefix(sin: Tensor, cos: Tensor, num_prefix: int) -> RopeTable:
    """Prepend ``num_prefix`` unrotated rows (``sin = 0``, ``cos = 1``) to ``[L, C, d]`` tables."""
    pad = sin.new_zeros(num_prefix, *sin.shape[1:])
    return torch.cat((pad, sin)), torch.cat((pad + 1.0, cos))


class VGGTRope2D:
    """VGGT's parameter-free 2D RoPE over the integer patch grid (``frequency = 100``)."""

    def __init__(self, head_dim: int, frequency: float = 100.0) -> None:
        if head_dim % 4:
            raise ValueError(f"VGGT 2D RoPE needs a head dimension divisible by 4, got {head_dim}")
        self.head_dim = head_dim
        self.frequency = frequency

    def table(self, h: int, w: int, num_prefix: int, device: torch.device | str | None = None) -> RopeTable:
        """``(sin, cos)`` ``[num_prefix + h*w, 2, D_head / 4]`` for a sequence of special + patch tokens."""
        d = self.head_dim // 2
        inv_freq = 1.0 / self.frequency ** (torch.arange(0, d, 2, device=device, dtype=torch.float32) / d)
        ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
        # +1: the official code shifts patch positions so that the special tokens alone sit at (0, 0)
        pos = torch.stack((ys.flatten(), xs.flatten()), dim=-1).float() + (1.0 if num_prefix else 0.0)
        pos = torch.cat((pos.new_zeros(num_prefix, 2), pos))  # [N, 2]
        angles = pos[:, :, None] * inv_freq  # [N, 2, d/2]: y angles for chunk 0, x angles for chunk 1
        return angles.sin(), angles.cos()


class DINOv3Rope(nn.Module):
    """DINOv3's RoPE; checkpoint key ``periods`` ``[D_head / 4]`` (a persistent float32 buffer)."""

    def __init__(self, head_dim: int, base: float = 100.0) -> None:
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"DINOv3 RoPE needs a head dimension divisible by 4, got {head_dim}")
        k = torch.arange(head_dim // 4, dtype=torch.float32)
        self.register_buffer("periods", base ** (2 * k / (head_dim // 2)), persistent=True)

    def table(self, h: int, w: int, num_prefix: int) -> RopeTable:
        """``(sin, cos)`` ``[num_prefix + h*w, 1, D_head / 2]``; the first ``num_prefix`` rows are the identity."""
        dd = {"device": self.periods.device, "dtype": torch.float32}
        coords_h = torch.arange(0.5, h, **dd) / h
        coords_w = torch.arange(0.5, w, **dd) / w
        coords = torch.stack(torch.meshgrid(coords_h, coords_w, indexing="ij"), dim=-1).flatten(0, 1)
        coords = 2.0 * coords - 1.0  # [h*w, 2] in [-1, 1]
        angles = 2 * math.pi * coords[:, :, None] / self.periods.float()  # [h*w, 2, D/4]
        angles = angles.flatten(1, 2)[:, None]  # [h*w, 1, D/2]: one half of the official tile(2)
        return _with_identity_prefix(angles.sin(), angles.cos(), num_prefix)
