"""LayerScale (Touvron et al., CaiT): a learned per-channel residual gain ``gamma``."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["LayerScale"]


class LayerScale(nn.Module):
    """``x * gamma`` with ``gamma [D]`` initialised to ``init_values`` (checkpoint key ``gamma``)."""

    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma

    def residual(self, x: Tensor, y: Tensor) -> Tensor:
        """``x + y * gamma`` in one pass (``addcmul``) instead of a multiply and an add."""
        return torch.addcmul(x, y, self.gamma)
