"""Latent Spatial Feature Pyramid (LSFP), paper eqs. 7-12, one pyramid level per group.

On the group's tokens reshaped to the patch grid, ``F' [N, D_V, h, w]``:

* eq. 7  ``F''  = DW(F')`` -- depth-wise ``k x k`` conv (``k = adapter.dw_kernel``, 3; paper silent);
* eq. 8  ``F''' = sigmoid(FC(GAP(F''))) * F''`` -- squeeze-and-excitation as in SENet:
  ``Linear(D_V, D_V / r) -> ReLU -> Linear(D_V / r, D_V)``, ``r = adapter.se_reduction`` (16);
* eq. 9  ``F^ = F' + PW(F''')`` -- point-wise conv with the residual;
* eq. 10 ``F~ = PW(F^) + PE`` -- point-wise projection to ``D^H_k`` plus the 2D sin-cos embedding;
  the paper cites DPT for it, so it is VGGT's DPT-head embedding, added with its 0.1 scale
  (:mod:`vg3s.adapters.posenc`);
* eq. 11 ``F- = R(F~)`` -- resampling by ``tau_k`` with DPT's resize layers (transposed conv for
  x n, identity for x 1, strided conv for / n; :mod:`vg3s.adapters.resample`);
* eq. 12 ``F = PW(F-)`` -- point-wise projection to the decoder width ``D``.

The equations put no activation or normalisation between these steps and neither do we.
:class:`InterpolatedProjection` is the "w/o LSFP" ablation: the paper replaces LSFP by "a naive
linear interpolation", i.e. bilinear resampling to the same ``tau_k`` grid plus a linear
projection to ``D`` (pixel-centre aligned, ``align_corners=False``, so level strides stay
``stride / tau_k``). Projection and interpolation commute; we project first, on fewer pixels.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .posenc import POS_EMBED_RATIO, sincos_embed_2d
from .resample import make_resample, scaled_size

__all__ = ["SqueezeExcite", "LSFPLevel", "InterpolatedProjection"]


class SqueezeExcite(nn.Module):
    """Channel gating ``x * sigmoid(fc2(relu(fc1(GAP(x)))))`` on ``[N, C, h, w]`` (eq. 8)."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels)

    def forward(self, x: Tensor) -> Tensor:
        gate = self.fc2(F.relu(self.fc1(x.mean(dim=(2, 3))))).sigmoid()  # [N, C]
        return x * gate[:, :, None, None].to(x.dtype)


class LSFPLevel(nn.Module):
    """One LSFP level: ``[N, D_V, h, w] -> [N, D, h_k, w_k]`` (eqs. 7-12).

    Args:
        dim: ``D_V``; hidden_dim: ``D^H_k``; out_dim: ``D``; tau: ``tau_k``.
        grid: the patch grid ``(h, w)`` (fixes the position embedding); aspect: image ``W / H``.
        dw_kernel: depth-wise kernel size; se_hidden: SE bottleneck width.
    """

    def __init__(self, dim: int, hidden_dim: int, out_dim: int, tau: float, grid: tuple[int, int], aspect: float,
                 dw_kernel: int, se_hidden: int) -> None:
        super().__init__()
        self.dw = nn.Conv2d(dim, dim, dw_kernel, padding=dw_kernel // 2, groups=dim)
        self.se = SqueezeExcite(dim, se_hidden)
        self.pw = nn.Conv2d(dim, dim, 1)
        self.proj = nn.Conv2d(dim, hidden_dim, 1)
        # fixed (not learned) and tied to the grid the adapter was built for; not saved in checkpoints
        self.register_buffer("pos_embed", POS_EMBED_RATIO * sincos_embed_2d(*grid, hidden_dim, aspect)[None],
                             persistent=False)
        self.resample = make_resample(hidden_dim, tau)
        self.out = nn.Conv2d(hidden_dim, out_dim, 1)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.pw(self.se(self.dw(x)))  # eqs. 7-9
        x = self.proj(x) + self.pos_embed.to(x.dtype)  # eq. 10
        return self.out(self.resample(x))  # eqs. 11-12


class InterpolatedProjection(nn.Module):
    """w/o LSFP: ``[N, D_V, h, w] -> [N, D, h_k, w_k]`` by a linear projection and bilinear resampling."""

    def __init__(self, dim: int, out_dim: int, tau: float, grid: tuple[int, int]) -> None:
        super().__init__()
        self.proj = nn.Conv2d(dim, out_dim, 1)
        self.size = scaled_size(grid, tau)

    def forward(self, x: Tensor) -> Tensor:
        x = self.proj(x)
        if tuple(x.shape[-2:]) != self.size:
            x = F.interpolate(x, size=self.size, mode="bilinear", align_corners=False)
        return x
