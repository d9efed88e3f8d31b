"""Model code of the example plugin: it builds on vg3s's public contracts only."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.interfaces import VFM, Adapter, ContractError, FeaturePyramid, PyramidSpec, VFMSpec, VFMTokens


class ExampleViT(VFM):
    """Conv patch embedding, learned position embedding, ``depth`` pre-norm transformer blocks.

    Every block's output is one token layer ``[B, S, h*w, dim]``.
    """

    default_width = 224

    def __init__(self, dim: int = 192, depth: int = 6, heads: int = 3, patch_size: int = 16, max_tokens: int = 1024,
                 frozen: bool = True, compute_dtype: str = "auto") -> None:
        super().__init__(frozen=frozen, compute_dtype=compute_dtype)
        self.num_layers, self.token_dims, self.patch_size = depth, (dim,) * depth, patch_size
        self.patch_embed = nn.Conv2d(3, dim, patch_size, patch_size)
        self.pos_embed = nn.Parameter(torch.randn(1, max_tokens, dim) * 0.02)
        self.blocks = nn.ModuleList(
            nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout=0.0, activation="gelu", batch_first=True,
                                       norm_first=True) for _ in range(depth))
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)
        self.freeze_()

    def forward_tokens(self, images: Tensor) -> VFMTokens:
        b, _, s, _, h, w = images.shape
        x = (images[:, -1].flatten(0, 1) - self.mean) / self.std  # current frame only
        x = self.patch_embed(x).flatten(2).transpose(1, 2)
        if x.shape[1] > self.pos_embed.shape[1]:
            raise ContractError(f"ExampleViT supports at most {self.pos_embed.shape[1]} patches, got {x.shape[1]}")
        x = x + self.pos_embed[:, : x.shape[1]]
        layers = []
        for blk in self.blocks:
            x = blk(x)
            layers.append(x.view(b, s, *x.shape[1:]))
        grid = (h // self.patch_size, w // self.patch_size)
        return VFMTokens(layers, [grid] * self.num_layers, [self.patch_size] * self.num_layers, (h, w))


class ExamplePyramid(Adapter):
    """Mean of ``levels`` consecutive layer groups, a linear projection, resampling by 2, 1, 1/2, ...."""

    def __init__(self, spec: VFMSpec, out_dim: int, levels: int = 4) -> None:
        super().__init__(spec, out_dim)
        if len(set(spec.token_dims)) > 1 or len(set(spec.grids)) > 1:
            raise ContractError("ExamplePyramid needs a ViT-style VFM (one token width and grid for every layer)")
        if spec.num_layers % levels:
            raise ContractError(f"adapter.levels={levels} must divide the VFM's {spec.num_layers} layers")
        self.levels = levels
        self.proj = nn.ModuleList(nn.Linear(spec.token_dims[0], out_dim) for _ in range(levels))
        self.factors = [2.0 ** (1 - k) for k in range(levels)]

    @property
    def pyramid(self) -> PyramidSpec:
        """What :meth:`forward` returns, declared up front: the decoder is built from it."""
        return PyramidSpec(tuple(self.in_spec.strides[0] / f for f in self.factors), self.out_dim)

    def forward(self, tokens: VFMTokens) -> FeaturePyramid:
        m = len(tokens.layers) // self.levels
        h, w = tokens.grids[0]
        maps = []
        for k, (proj, factor) in enumerate(zip(self.proj, self.factors)):
            x = proj(torch.stack(tokens.layers[k * m:(k + 1) * m]).mean(0))  # [B, S, L, D]
            x = x.transpose(-1, -2).unflatten(-1, (h, w))  # [B, S, D, h, w]
            size = (max(1, round(h * factor)), max(1, round(w * factor)))
            maps.append(F.interpolate(x.flatten(0, 1), size=size, mode="bilinear").unflatten(0, x.shape[:2]))
        return FeaturePyramid(maps, list(self.pyramid.strides))
