"""Small building blocks of the GaussianFormer-2 encoder (reference ``model/encoder/gaussian_encoder``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.ops.dropout import Dropout

from .anchors import OPA, ROT, SCALE, XYZ

__all__ = ["linear_relu_ln", "AnchorEncoder", "AsymmetricFFN"]


def linear_relu_ln(dim: int, in_loops: int, out_loops: int, input_dim: int | None = None) -> nn.Sequential:
    """``([Linear, ReLU] * in_loops + [LayerNorm]) * out_loops`` (reference ``linear_relu_ln``)."""
    layers: list[nn.Module] = []
    width = dim if input_dim is None else input_dim
    for _ in range(out_loops):
        for _ in range(in_loops):
            # not in place: on a linear's [B, J, D] output (a view of its 2-D result) an in-place ReLU makes
            # autograd rebuild the base (CopySlices + AsStrided backward), ~2x the cost of the ReLU's own backward
            layers += [nn.Linear(width, dim), nn.ReLU()]
            width = dim
        layers.append(nn.LayerNorm(dim))
    return nn.Sequential(*layers)


class AnchorEncoder(nn.Module):
    """Anchor embedding (reference ``SparseGaussian3DEncoder``): ``[B, J, 11 + C] -> [B, J, D]``.

    One ``[Linear, ReLU, LN] x 2`` MLP per property group (xyz, scale, rotation, opacity, semantics) on
    the raw logit-space values, summed, then one more such MLP.
    """

    def __init__(self, dim: int, num_logits: int) -> None:
        super().__init__()
        widths = [s.stop - s.start for s in (XYZ, SCALE, ROT, OPA)] + [num_logits]
        self.parts = nn.ModuleList(linear_relu_ln(dim, 1, 2, w) for w in widths)
        self.output = linear_relu_ln(dim, 1, 2)

    def forward(self, anchor: Tensor) -> Tensor:
        """``[B, J, 11 + C] -> [B, J, D]``: the five part MLPs batched (same values as running each on its slice
        and summing; one block-diagonal first layer and one batched second layer instead of ten small linears)."""
        # the parts read consecutive slices (xyz, scale, rotation, opacity, semantics) in anchor order, so their
        # first linears are one block-diagonal matrix; each part: Linear, ReLU, LN, Linear, ReLU, LN
        first = [mlp[0] for mlp in self.parts]
        second = [mlp[3] for mlp in self.parts]
        x = F.linear(anchor, torch.block_diag(*(lin.weight for lin in first)), torch.cat([lin.bias for lin in first]))
        x = self._part_norm(torch.relu(x), 2)  # [B, J, 5 D]
        w2 = torch.stack([lin.weight for lin in second])  # [5, D, D]
        x = torch.einsum("bjpi,poi->bjpo", x.unflatten(-1, (len(second), -1)), w2) + torch.stack(
            [lin.bias for lin in second])
        x = self._part_norm(torch.relu(x).flatten(-2), 5)
        return self.output(x.unflatten(-1, (len(second), -1)).sum(-2))

    def _part_norm(self, x: Tensor, index: int) -> Tensor:
        """Each part's LayerNorm ``self.parts[p][index]`` on its ``D`` channels of ``x [B, J, 5 D]``: a group norm
        with one group per part (the same statistics and affine map, in one kernel)."""
        norms = [mlp[index] for mlp in self.parts]
        weight, bias = torch.cat([n.weight for n in norms]), torch.cat([n.bias for n in norms])
        return F.group_norm(x.reshape(-1, x.shape[-1]), len(norms), weight, bias, norms[0].eps).view(x.shape)


class AsymmetricFFN(nn.Module):
    """``Linear(D, H) -> ReLU -> Dropout -> Linear(H, D) -> Dropout`` without identity (``add_identity=False``);
    the dropout is :class:`vg3s.ops.dropout.Dropout`."""

    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), Dropout(dropout),  # ReLU: see linear_relu_ln
                                    nn.Linear(hidden, dim), Dropout(dropout))

    def forward(self, x: Tensor) -> Tensor:
        """``[..., D] -> [..., D]``."""
        return self.layers(x)
