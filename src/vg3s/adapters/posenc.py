"""The 2D sin-cos position embedding of VGGT's DPT head (used by ``dpt`` and by LSFP's eq. 10).

Follows ``vggt/heads/utils.py``: a UV grid normalised so the image diagonal has half-length 1
(the MoGe view-plane convention, pixel centres), each axis embedded with ``dim / 4`` frequencies
``omega_0 ** -(i / (dim / 4))`` as ``[sin, cos]``, x first, then y; the heads add it scaled by 0.1.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["uv_grid", "sincos_embed_2d", "POS_EMBED_RATIO"]

#: VGGT's DPT head adds ``0.1 * PE`` (``_apply_pos_embed(..., ratio=0.1)``)
POS_EMBED_RATIO = 0.1


def uv_grid(h: int, w: int, aspect: float) -> Tensor:
    """Pixel-centre UV coordinates ``[h, w, 2]`` (u right, v down) of an ``aspect = W / H`` image."""
    diag = (aspect**2 + 1.0) ** 0.5
    span_x, span_y = aspect / diag, 1.0 / diag
    u = torch.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, w, dtype=torch.float64)
    v = torch.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, h, dtype=torch.float64)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack((uu, vv), dim=-1)


def sincos_embed_2d(h: int, w: int, dim: int, aspect: float, omega_0: float = 100.0) -> Tensor:
    """Position embedding ``[dim, h, w]`` (float32) of an ``h x w`` map; ``dim`` must be a multiple of 4."""
    if dim % 4:
        raise ValueError(f"the 2D sin-cos position embedding needs a channel count divisible by 4, got {dim}")
    quarter = dim // 4
    omega = 1.0 / omega_0 ** (torch.arange(quarter, dtype=torch.float64) / quarter)  # [dim/4]
    uv = uv_grid(h, w, aspect)  # [h, w, 2]
    parts = []
    for axis in (0, 1):  # x (u) then y (v)
        angle = uv[..., axis, None] * omega  # [h, w, dim/4]
        parts += [angle.sin(), angle.cos()]
    return torch.cat(parts, dim=-1).permute(2, 0, 1).float().contiguous()
