"""DINOv2 (Oquab et al. 2023) as a frozen VFM: one token layer per block, ``D_V = d``.

Follows ``facebookresearch/dinov2`` (``dinov2/models/vision_transformer.py``,
``dinov2/hub/backbones.py``): token order ``[CLS, registers, patches]``; the learned
``pos_embed`` (trained for 518 px, a 37 x 37 grid + CLS) is added before the registers are
inserted and is resized bicubically to other grids (``_reg`` models: antialias, exact output
size; plain models: no antialias, the historical ``+0.1`` scale-factor offset). LayerNorm
eps 1e-6, LayerScale, GELU MLP (ViT-g: fused SwiGLU). Layer ``j`` is the final-norm patch
tokens after block ``j``, as ``get_intermediate_layers(x, n=depth, norm=True)`` returns them.

The module :class:`DINOv2ViT` is also VGGT's and DGGT's ``patch_embed``. Official weights:
``dinov2_vit{s,b,l,g}14[_reg4]_pretrain.pth`` (Apache-2.0), loaded with no prefix.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.vfm.base import EncoderVFM, build_variant
from vg3s.vfm.layers import Block, PatchEmbed, ViTBackbone, init_vit_weights_
from vg3s.vfm.loading import CheckpointLayout

__all__ = ["DINOv2ViT", "DINOv2", "dinov2", "build_dinov2", "VARIANTS"] + [
    "dinov2_tiny", "dinov2_deep", "dinov2_small", "dinov2_vits14", "dinov2_vitb14", "dinov2_vitl14", "dinov2_vitg14",
    "dinov2_vits14_reg", "dinov2_vitb14_reg", "dinov2_vitl14_reg", "dinov2_vitg14_reg",
]


class DINOv2ViT(ViTBackbone):
    """The DINOv2 vision transformer with the official attribute names.

    Args:
        img_size: the training size that fixes ``pos_embed`` (``(img_size / patch)^2 + 1`` rows).
        num_register_tokens: 0 (plain) or 4 (``_reg``).
        interpolate_antialias / interpolate_offset: how ``pos_embed`` is resized (see module doc).
        init_values: LayerScale init (1.0 in every official DINOv2 model).
    """

    def __init__(self, *, embed_dim: int, depth: int, num_heads: int, patch_size: int = 14, mlp_ratio: float = 4.0,
                 ffn: str = "mlp", num_register_tokens: int = 0, img_size: int = 518,
                 interpolate_antialias: bool = False, interpolate_offset: float = 0.1,
                 init_values: float = 1.0) -> None:
        super().__init__()
        self.patch_size, self.embed_dim = patch_size, embed_dim
        self.num_register_tokens = num_register_tokens
        self.num_prefix = 1 + num_register_tokens
        self.interpolate_antialias, self.interpolate_offset = interpolate_antialias, interpolate_offset
        grid = img_size // patch_size
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim)) \
            if num_register_tokens else None
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio, init_values=init_values, norm_eps=1e-6, ffn=ffn)
            for _ in range(depth))
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # iBOT masking (vg3s.vfm.pretrain.ssl)
        # official init: pos_embed trunc-normal 0.02, CLS and registers normal 1e-6, timm Linear init
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        init_vit_weights_(self)

    def interpolate_pos_encoding(self, h: int, w: int) -> Tensor:
        """``pos_embed`` for an ``h x w`` patch grid: ``[1, 1 + h*w, D]``."""
        pos = self.pos_embed
        n = pos.shape[1] - 1
        m = int(math.sqrt(n))
        if h == w == m:
            return pos
        patch = pos[:, 1:].float().reshape(1, m, m, -1).permute(0, 3, 1, 2)
        if self.interpolate_offset:
            # the official work-around: scale factors from a slightly enlarged target grid
            size_kw: dict[str, Any] = {"scale_factor": ((h + self.interpolate_offset) / m,
                                                        (w + self.interpolate_offset) / m)}
        else:
            size_kw = {"size": (h, w)}
        patch = F.interpolate(patch, mode="bicubic", antialias=self.interpolate_antialias, **size_kw)
        patch = patch.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat((pos[:, :1].float(), patch), dim=1).to(pos.dtype)

    def prepare_tokens(self, x: Tensor, masks: Tensor | None = None) -> tuple[Tensor, None]:
        h, w = x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size
        t = self.patch_embed(x)
        if masks is not None:  # iBOT: masked patch embeddings become the mask token, before the positions
            t = torch.where(masks[..., None], self.mask_token.to(t.dtype)[None], t)
        t = torch.cat((self.cls_token.expand(t.shape[0], -1, -1).to(t.dtype), t), dim=1)
        t = t + self.interpolate_pos_encoding(h, w)
        if self.register_tokens is not None:
            t = torch.cat((t[:, :1], self.register_tokens.expand(t.shape[0], -1, -1).to(t.dtype), t[:, 1:]), dim=1)
        return t, None


class DINOv2(EncoderVFM):
    """Frozen DINOv2: ``N = depth`` layers of ``[B, S, h*w, d]``, patch 14, trained at 518 px."""

    default_width = 518
    layout = CheckpointLayout("DINOv2", prefix="", dropped=(),
                              files="dinov2_vitl14_reg4_pretrain.pth from dl.fbaipublicfiles.com/dinov2")


def dinov2(variant: str, embed_dim: int, depth: int, num_heads: int, *, registers: int, ffn: str = "mlp",
           img_size: int = 518, frozen: bool = True, compute_dtype: str = "auto") -> DINOv2:
    """The shared DINOv2 builder (random weights); the variant functions below fix its sizes."""
    vit = DINOv2ViT(embed_dim=embed_dim, depth=depth, num_heads=num_heads, ffn=ffn, num_register_tokens=registers,
                    img_size=img_size, interpolate_antialias=bool(registers),
                    interpolate_offset=0.0 if registers else 0.1)
    return DINOv2(vit, variant=variant, frozen=frozen, compute_dtype=compute_dtype)


def dinov2_tiny(**kw: Any) -> DINOv2:
    """CPU demo size: width 64, 4 blocks, 4 heads, 4 registers, pos_embed for 224 px (~0.2M parameters)."""
    return dinov2("tiny", 64, 4, 4, registers=4, img_size=224, **kw)


def dinov2_deep(**kw: Any) -> DINOv2:
    """CPU demo size with N = 12: width 64, 12 blocks, 4 heads, 4 registers, 224-px pos_embed (~0.7M parameters)."""
    return dinov2("deep", 64, 12, 4, registers=4, img_size=224, **kw)


def dinov2_small(**kw: Any) -> DINOv2:
    """CPU test size: width 128, 12 blocks (N = 12), 4 heads, 4 registers, 224-px pos_embed (~2.5M parameters)."""
    return dinov2("small", 128, 12, 4, registers=4, img_size=224, **kw)


def dinov2_vits14(**kw: Any) -> DINOv2:
    """DINOv2 ViT-S/14 (384 wide, 12 blocks, 6 heads; 21M parameters)."""
    return dinov2("vits14", 384, 12, 6, registers=0, **kw)


def dinov2_vitb14(**kw: Any) -> DINOv2:
    """DINOv2 ViT-B/14 (768 wide, 12 blocks, 12 heads; 86M parameters)."""
    return dinov2("vitb14", 768, 12, 12, registers=0, **kw)


def dinov2_vitl14(**kw: Any) -> DINOv2:
    """DINOv2 ViT-L/14 (1024 wide, 24 blocks, 16 heads; 304M parameters)."""
    return dinov2("vitl14", 1024, 24, 16, registers=0, **kw)


def dinov2_vitg14(**kw: Any) -> DINOv2:
    """DINOv2 ViT-g/14 (1536 wide, 40 blocks, 24 heads, fused SwiGLU; 1.1B parameters)."""
    return dinov2("vitg14", 1536, 40, 24, registers=0, ffn="swiglufused", **kw)


def dinov2_vits14_reg(**kw: Any) -> DINOv2:
    """DINOv2 ViT-S/14 with 4 registers."""
    return dinov2("vits14_reg", 384, 12, 6, registers=4, **kw)


def dinov2_vitb14_reg(**kw: Any) -> DINOv2:
    """DINOv2 ViT-B/14 with 4 registers."""
    return dinov2("vitb14_reg", 768, 12, 12, registers=4, **kw)


def dinov2_vitl14_reg(**kw: Any) -> DINOv2:
    """DINOv2 ViT-L/14 with 4 registers (the paper's VG3S-DINOv2 backbone; 304M parameters)."""
    return dinov2("vitl14_reg", 1024, 24, 16, registers=4, **kw)


def dinov2_vitg14_reg(**kw: Any) -> DINOv2:
    """DINOv2 ViT-g/14 with 4 registers (fused SwiGLU)."""
    return dinov2("vitg14_reg", 1536, 40, 24, registers=4, ffn="swiglufused", **kw)


VARIANTS = {
    "tiny": dinov2_tiny, "deep": dinov2_deep, "small": dinov2_small,
    "vits14": dinov2_vits14, "vitb14": dinov2_vitb14, "vitl14": dinov2_vitl14, "vitg14": dinov2_vitg14,
    "vits14_reg": dinov2_vits14_reg, "vitb14_reg": dinov2_vitb14_reg, "vitl14_reg": dinov2_vitl14_reg,
    "vitg14_reg": dinov2_vitg14_reg,
}


def build_dinov2(variant: str = "vitl14_reg", weights: str | None = None, frozen: bool = True,
                 compute_dtype: str = "auto", grad_checkpoint: bool = False) -> DINOv2:
    """Build a DINOv2 VFM from its config fields (``vg3s.vfm.configs.DINOv2Config``)."""
    return build_variant("DINOv2", VARIANTS, variant, weights, frozen, compute_dtype, grad_checkpoint)
