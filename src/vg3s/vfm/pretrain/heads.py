"""Light prediction heads used only while pretraining (dropped when the backbone is exported).

VGGT predicts depth and point maps with DPT heads on aggregator layers ``[4, 11, 17, 23]`` and the
camera from the last layer's camera token (``tokens_list[-1][:, :, 0]``, a 4-block trunk with 4
refinement steps). At demo scale those heads would outweigh the backbone, so vg3s uses light
stand-ins that keep the same inputs and outputs:

* :class:`DenseHead` -- a shared LayerNorm per chosen layer, a linear projection per layer, their
  sum, a GELU MLP and a linear map to ``patch^2 * C`` values per token, pixel-shuffled to full
  resolution. Every output pixel is read from its own patch token, so the dense targets must be
  encoded in the backbone's tokens (as in the DPT head, whose first stage is also per token).
* :class:`CameraHead` -- LayerNorm + a two-layer MLP from the camera token to VGGT's 9-d
  ``absT_quaR_FoV`` pose encoding (no refinement loop).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.interfaces import VFMSpec, VFMTokens

__all__ = ["spread_layers", "DenseHead", "CameraHead", "POSE_DIM"]

#: VGGT's pose encoding: translation (3), quaternion (4), field of view (2)
POSE_DIM = 9


def spread_layers(num_layers: int, count: int = 4) -> tuple[int, ...]:
    """``count`` layer indices spread over ``0..num_layers-1`` ending at the last one.

    For 24 layers this gives VGGT's DPT choice ``(5, 11, 17, 23)`` up to the first index (VGGT: 4);
    for 4 layers ``(0, 1, 2, 3)``.
    """
    count = min(count, num_layers)
    return tuple(sorted({round((k + 1) * num_layers / count) - 1 for k in range(count)}))


class DenseHead(nn.Module):
    """Per-pixel predictions from per-layer patch tokens.

    Args:
        spec: the backbone's token layout (one patch grid and stride shared by the chosen layers).
        out_channels: ``C`` values per pixel.
        layers: indices of the token layers to read (default :func:`spread_layers`).
        width: hidden width.

    ``forward(tokens) -> [B, S, C, H, W]`` with ``H, W`` the image size of the tokens.
    """

    def __init__(self, spec: VFMSpec, out_channels: int, layers: tuple[int, ...] | None = None,
                 width: int = 128) -> None:
        super().__init__()
        self.layers = tuple(layers) if layers is not None else spread_layers(spec.num_layers)
        strides = {spec.strides[j] for j in self.layers}
        if len(strides) != 1 or len({spec.grids[j] for j in self.layers}) != 1:
            raise ValueError(f"DenseHead needs layers with one patch grid and stride, got strides {strides}")
        self.patch = strides.pop()
        self.out_channels = out_channels
        self.norms = nn.ModuleList(nn.LayerNorm(spec.token_dims[j]) for j in self.layers)
        self.projects = nn.ModuleList(nn.Linear(spec.token_dims[j], width) for j in self.layers)
        self.mlp = nn.Sequential(nn.GELU(), nn.Linear(width, width), nn.GELU(),
                                 nn.Linear(width, self.patch * self.patch * out_channels))

    def forward(self, tokens: VFMTokens) -> Tensor:
        x = sum(proj(norm(tokens.layers[j])) for j, norm, proj in zip(self.layers, self.norms, self.projects))
        y = self.mlp(x)  # [B, S, h*w, p*p*C]
        b, s = y.shape[:2]
        h, w = tokens.grids[self.layers[0]]
        y = y.transpose(-1, -2).reshape(b * s, -1, h, w)
        return F.pixel_shuffle(y, self.patch).unflatten(0, (b, s))


class CameraHead(nn.Module):
    """``camera tokens [B, S, D] -> pose encodings [B, S, 9]`` (translation, quaternion, FoV)."""

    def __init__(self, dim: int, hidden: int | None = None) -> None:
        super().__init__()
        hidden = hidden or dim
        self.token_norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, POSE_DIM))

    def forward(self, camera_tokens: Tensor) -> Tensor:
        out = self.mlp(self.token_norm(camera_tokens))
        # VGGT's activations: translation and quaternion linear, FoV relu
        return torch.cat((out[..., :7], F.relu(out[..., 7:])), dim=-1)
