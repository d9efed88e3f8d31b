"""Grouped Adaptive Token Fusion (GATF), paper eqs. 3-5.

What the MLP sees: the token features of **one layer at a time**. ``MLP_k`` maps each token's
``D_V``-vector of each of the group's ``M`` layers to one score, the same MLP for all ``M`` layers;
the softmax then runs over the ``M`` scores of a token. This is what eq. 4's shapes say -- it maps
``G_k in R^{M x L x D_V}`` to ``omega_k in R^{M x L}``, i.e. it acts on the feature axis and
keeps the layer and token axes -- and it keeps the MLP's size independent of ``M``, so the
grouping ablation (Table 5, ``K = 1 .. 6``) changes how layers are grouped, not the fusion
network's capacity per layer. (Feeding the group's concatenation, ``M * D_V`` inputs per token,
would instead tie every weight to a fixed layer position and grow with ``M``.)

The paper does not give the MLP's depth or width: we use ``Linear(D_V, r D_V) -> GELU ->
Linear(r D_V, 1)`` with ``r = adapter.gatf_hidden_ratio`` (0.25), GELU as in TATR.

``adaptive=False`` is the "w/o GATF" ablation (Table 4): uniform weights ``1 / M`` over the
group's layers, i.e. the mean, followed by the same LayerNorm (the normalisation of eq. 5 is
not what the ablation removes; only the adaptive weighting is).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["GroupFusion"]


class GroupFusion(nn.Module):
    """Fuse one group of ``M`` layers: ``LN(sum_m omega_m * G_m)`` with ``omega = softmax_m(MLP(G_m))``.

    Args:
        dim: ``D_V``.
        hidden: score-MLP hidden width.
        adaptive: ``False`` replaces the MLP weights by uniform ``1 / M`` (w/o GATF).
    """

    def __init__(self, dim: int, hidden: int, adaptive: bool = True) -> None:
        super().__init__()
        self.score = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 1)) if adaptive else None
        self.norm = nn.LayerNorm(dim)

    def weights(self, layers: Sequence[Tensor]) -> Tensor:
        """The group's ``M`` layers, each ``[B, S, L, D_V]`` -> per-token weights ``omega [B, S, M, L]`` (sum 1
        over ``M``)."""
        if self.score is None:
            return layers[0].new_full((*layers[0].shape[:2], len(layers), layers[0].shape[2]), 1.0 / len(layers))
        # softmax in fp32 even under bf16 autocast: the weights must sum to 1 to within rounding
        return torch.stack([self.score(x).squeeze(-1) for x in layers], dim=2).float().softmax(dim=2)

    def forward(self, layers: Sequence[Tensor]) -> Tensor:
        """The group's ``M`` layers, each ``[B, S, L, D_V]`` -> fused tokens ``[B, S, L, D_V]``.

        The layers are summed one by one rather than stacked into ``[B, S, M, L, D_V]``: at VGGT-1B's paper
        input a stacked group is ~57 M values per copy, and the weighted sum over it needs a permuted copy.
        """
        if self.score is None:
            return self.norm(sum(layers) / len(layers))
        w = self.weights(layers)
        fused = sum(w[:, :, m, :, None].to(x.dtype) * x for m, x in enumerate(layers))
        return self.norm(fused)
