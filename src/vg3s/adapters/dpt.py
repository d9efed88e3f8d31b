"""``dpt``: VGGT's DPT head as an adapter -- the paper's "w/o HGFA" baseline (Table 3).

Follows ``vggt/heads/dpt_head.py`` (``DPTHead(2048, features=256, out_channels=[256, 512, 1024,
1024], intermediate_layer_idx=[4, 11, 17, 23], pos_embed=True)``) up to the fusion, with its
attribute names, so a VGGT ``depth_head`` state dict loads into it key for key (``strict=False``:
its output convs have no counterpart here, our ``pyramid_projects`` none there):

1. four VFM layers (``layers``; VGGT's ``[4, 11, 17, 23]`` scaled to the depth), each through the
   **shared** ``norm`` (LayerNorm over ``D_V``), reshaped to the patch grid;
2. ``projects[i]``: 1x1 conv to ``out_channels[i]``, plus the sin-cos UV embedding x 0.1;
3. ``resize_layers[i]``: x4 (ConvTranspose k4 s4), x2 (ConvTranspose k2 s2), x1 (identity),
   x0.5 (Conv k3 s2 p1);
4. ``scratch.layer{1..4}_rn``: 3x3 conv to ``features`` (no bias);
5. RefineNet fusion from coarse to fine: ``refinenet4`` on layer 4, then ``refinenet3, 2, 1``
   each adding the upsampled coarser path to ``RCU1(lateral)``, then ``RCU2``.

The pyramid: where VGGT upsamples the finest fused map to the image and predicts depth, we
keep the **fused map at each of the four scales** (the ``RCU2`` output of each refinenet, at
x4 / x2 / x1 / x0.5 of the patch grid -- the same scales as HGFA's ``tau``, so Table 3 compares
adapters at equal pyramid geometry) and project each to ``D`` with ``pyramid_projects[i]`` (1x1).
A refinenet's upsample + ``out_conv`` feeds the next finer refinenet; ``refinenet1`` has no
finer one, so it has no ``out_conv`` (VGGT's output convs are dropped with the prediction head).

Config: :class:`vg3s.adapters.configs.DPTConfig`.
"""

from __future__ import annotations

from typing import Any

import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.interfaces import Adapter, FeaturePyramid, PyramidSpec, VFMSpec, VFMTokens

from .configs import DPTConfig
from .posenc import POS_EMBED_RATIO, sincos_embed_2d
from .resample import make_resample
from .validation import Problems

__all__ = ["DPT", "build_dpt", "scaled_layers", "ResidualConvUnit", "FeatureFusionBlock", "DPT_SCALES"]

#: VGGT's reassembly layers for its 24-block aggregator
VGGT_LAYERS = (4, 11, 17, 23)
#: resize factors of ``resize_layers`` (x4, x2, x1, x0.5)
DPT_SCALES = (4.0, 2.0, 1.0, 0.5)


def scaled_layers(num_layers: int) -> list[int]:
    """VGGT's ``[4, 11, 17, 23]`` scaled to a depth of ``num_layers``: ``round(i * (N - 1) / 23)``.

    Identity at ``N = 24``; ``N = 12`` gives DPT's ViT-B hooks ``[2, 5, 8, 11]``.
    """
    return [int(i * (num_layers - 1) / 23 + 0.5) for i in VGGT_LAYERS]


class ResidualConvUnit(nn.Module):
    """``relu(x) + conv2(relu(conv1(relu(x))))``, 3x3 convs.

    VGGT applies an in-place ReLU to the input, so its skip connection carries ``relu(x)``, not
    ``x``; we reproduce that result without the in-place op.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        return x + self.conv2(F.relu(self.conv1(x)))


class FeatureFusionBlock(nn.Module):
    """RefineNet block: ``fused = RCU2(path + RCU1(lateral))``; ``to_finer`` = bilinear up + ``out_conv``.

    ``has_residual=False`` (``refinenet4``) has no lateral input and no ``resConfUnit1``;
    ``has_out_conv=False`` (``refinenet1``) never feeds a finer block.
    """

    def __init__(self, features: int, has_residual: bool = True, has_out_conv: bool = True) -> None:
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(features) if has_residual else None
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1) if has_out_conv else None

    def forward(self, path: Tensor, lateral: Tensor | None = None) -> Tensor:
        """Fused map at the lateral's scale ``[N, F, h, w]``."""
        if self.resConfUnit1 is not None and lateral is not None:
            path = path + self.resConfUnit1(lateral)
        return self.resConfUnit2(path)

    def to_finer(self, fused: Tensor, size: tuple[int, int]) -> Tensor:
        """The input ``path`` of the next finer block (VGGT: ``align_corners=True``)."""
        assert self.out_conv is not None, "refinenet1 has no finer block"
        return self.out_conv(F.interpolate(fused, size=size, mode="bilinear", align_corners=True))


class DPT(Adapter):
    """``VFMTokens`` -> 4-level :class:`FeaturePyramid` at x4 / x2 / x1 / x0.5 of the patch grid, width ``D``."""

    def __init__(self, spec: VFMSpec, out_dim: int, features: int, out_channels: list[int], layers: list[int]) -> None:
        super().__init__(spec, out_dim)
        self.layers = list(layers)
        dim = spec.token_dims[self.layers[0]]
        self.grid = tuple(spec.grids[self.layers[0]])
        stride = float(spec.strides[self.layers[0]])
        self.level_strides = [stride / s for s in DPT_SCALES]
        aspect = spec.image_size[1] / spec.image_size[0]

        self.norm = nn.LayerNorm(dim)
        self.projects = nn.ModuleList(nn.Conv2d(dim, oc, 1) for oc in out_channels)
        for i, oc in enumerate(out_channels):  # fixed, tied to the built grid; not saved in checkpoints
            self.register_buffer(f"pos_embed{i}", POS_EMBED_RATIO * sincos_embed_2d(*self.grid, oc, aspect)[None],
                                 persistent=False)
        self.resize_layers = nn.ModuleList(make_resample(oc, s) for oc, s in zip(out_channels, DPT_SCALES))
        self.scratch = nn.Module()
        for i, oc in enumerate(out_channels, start=1):
            setattr(self.scratch, f"layer{i}_rn", nn.Conv2d(oc, features, 3, padding=1, bias=False))
        self.scratch.refinenet1 = FeatureFusionBlock(features, has_out_conv=False)
        self.scratch.refinenet2 = FeatureFusionBlock(features)
        self.scratch.refinenet3 = FeatureFusionBlock(features)
        self.scratch.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        self.pyramid_projects = nn.ModuleList(nn.Conv2d(features, out_dim, 1) for _ in out_channels)

    @property
    def pyramid(self) -> PyramidSpec:
        return PyramidSpec(tuple(self.level_strides), self.out_dim)

    def forward(self, tokens: VFMTokens) -> FeaturePyramid:
        b, s = tokens.layers[0].shape[:2]
        h, w = self.grid
        rn = []  # lateral maps after resize + layer{i}_rn, finest first
        for i, j in enumerate(self.layers):
            x = self.norm(tokens.layers[j]).reshape(b * s, h, w, -1).permute(0, 3, 1, 2)  # [B*S, D_V, h, w]
            x = self.projects[i](x) + getattr(self, f"pos_embed{i}").to(x.dtype)
            rn.append(getattr(self.scratch, f"layer{i + 1}_rn")(self.resize_layers[i](x)))

        fused: list[Tensor] = [None] * 4  # type: ignore[list-item]
        path = rn[3]
        for i in (3, 2, 1, 0):  # refinenet4 (coarsest) -> refinenet1 (finest)
            block = getattr(self.scratch, f"refinenet{i + 1}")
            fused[i] = block(path, None if i == 3 else rn[i])
            if i:
                path = block.to_finer(fused[i], tuple(rn[i - 1].shape[-2:]))
        levels = [proj(f) for proj, f in zip(self.pyramid_projects, fused)]
        return FeaturePyramid([x.reshape(b, s, *x.shape[1:]).contiguous() for x in levels], list(self.level_strides))


def build_dpt(spec: VFMSpec, out_dim: int, **fields: Any) -> DPT:
    """Build the DPT adapter; ``fields`` are ``DPTConfig`` fields (missing ones take the defaults).

    Raises:
        vg3s.errors.ConfigError: listing every invalid or unknown field, each with its key and fix.
    """
    p = Problems("dpt")
    cfg = p.config(DPTConfig, fields)
    n = spec.num_layers
    layers = scaled_layers(n) if cfg.layers is None else list(cfg.layers)
    key = "layers" if cfg.layers is not None else None
    if p.require(len(layers) == 4 and all(isinstance(j, int) and 0 <= j < n for j in layers), "layers",
                 f"must be 4 layer indices in [0, {n - 1}] (one per resize scale x4, x2, x1, x0.5), got "
                 f"{layers}; or null for {scaled_layers(n)}"):
        picked = {(spec.token_dims[j], tuple(spec.grids[j]), spec.strides[j]) for j in layers}
        p.require(len(picked) == 1, key,
                  f"dpt shares one LayerNorm over its 4 layers {layers}, so they need one width and patch grid; "
                  f"got {sorted(picked)}; pick layers of equal width (use adapter=fpn for CNN backbones)")
    oc = list(cfg.out_channels)
    p.require(len(oc) == 4 and all(isinstance(c, int) and c > 0 and c % 4 == 0 for c in oc), "out_channels",
              f"must be 4 positive multiples of 4 (one per layer; the sin-cos embedding needs multiples of 4), "
              f"got {oc}; VGGT uses [256, 512, 1024, 1024]")
    p.require(isinstance(cfg.features, int) and cfg.features > 0, "features",
              f"must be a positive integer (VGGT: 256), got {cfg.features!r}")
    p.require(isinstance(out_dim, int) and out_dim >= 1, None,
              f"the decoder width D (model.dim) must be a positive integer, got {out_dim!r}")
    p.raise_if_any()
    return DPT(spec, out_dim, cfg.features, oc, layers)

