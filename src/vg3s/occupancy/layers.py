"""Small building blocks of the GaussianFormer-2 encoder (reference ``model/encoder/gaussian_encoder``)."""

from __future__ import annotations

from torch import Tensor, nn

from vg3s.ops.dropout import Dropout

from .anchors import OPA, ROT, SCALE, SEM, XYZ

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
        # five small MLPs, not one batched one: a block-diagonal first layer, a batched second layer and a group
        # norm for the per-part LayerNorms measured 2x slower on the CPU (group_norm is 4x five native LNs)
        embed = sum(mlp(anchor[..., s]) for mlp, s in zip(self.parts, (XYZ, SCALE, ROT, OPA, SEM)))
        return self.output(embed)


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
