"""DINOv3 (Simeoni et al. 2025) as a frozen VFM: one token layer per block, ``D_V = d``.

Follows ``facebookresearch/dinov3`` (``dinov3/models/vision_transformer.py``,
``dinov3/hub/backbones.py``): no learned position embedding but RoPE (base 100, "separate"
coordinate normalisation, float32) on the patch tokens; token order
``[CLS, 4 storage tokens, patches]``; LayerNorm eps 1e-5 (``layernormbf16``); LayerScale
init 1e-5; the qkv bias of the keys masked out (``mask_k_bias``); GELU MLP or SwiGLU for the
``plus`` / 7B models. Layer ``j`` is the final-norm patch tokens after block ``j``, as
``get_intermediate_layers(x, n=depth, norm=True)`` returns them.

:class:`DINOv3ViT` is also DVGT's ``patch_embed``. Official weights:
``dinov3_<arch>_pretrain_lvd1689m-<hash>.pth`` (DINOv3 License, gated), loaded with no prefix;
the ``local_cls_norm`` / ``cls_norm`` of some checkpoints (SAT-493M ViT-L, 7B) only normalise
CLS / storage tokens and are dropped. Note that the SAT-493M weights expect their own
normalisation statistics, which vg3s does not apply.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from vg3s.vfm.base import EncoderVFM, build_variant
from vg3s.vfm.layers import Block, DINOv3Rope, PatchEmbed, RopeTable, ViTBackbone, init_vit_weights_
from vg3s.vfm.loading import CheckpointLayout

__all__ = ["DINOv3ViT", "DINOv3", "dinov3", "build_dinov3", "VARIANTS"] + [
    "dinov3_tiny", "dinov3_deep", "dinov3_small", "dinov3_vits16", "dinov3_vits16plus", "dinov3_vitb16",
    "dinov3_vitl16", "dinov3_vitl16plus", "dinov3_vith16plus", "dinov3_vit7b16",
]


class DINOv3ViT(ViTBackbone):
    """The DINOv3 vision transformer with the official attribute names (``rope_embed``, ``storage_tokens``)."""

    def __init__(self, *, embed_dim: int, depth: int, num_heads: int, patch_size: int = 16, ffn_ratio: float = 4.0,
                 ffn: str = "mlp", n_storage_tokens: int = 4, layerscale_init: float = 1e-5,
                 rope_base: float = 100.0) -> None:
        super().__init__()
        if embed_dim % (4 * num_heads):
            raise ValueError(f"DINOv3 needs embed_dim divisible by 4 * num_heads, got {embed_dim} and {num_heads}")
        self.patch_size, self.embed_dim = patch_size, embed_dim
        self.n_storage_tokens = n_storage_tokens
        self.num_prefix = 1 + n_storage_tokens
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.storage_tokens = nn.Parameter(torch.zeros(1, n_storage_tokens, embed_dim)) if n_storage_tokens else None
        self.rope_embed = DINOv3Rope(embed_dim // num_heads, base=rope_base)
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, ffn_ratio, init_values=layerscale_init, norm_eps=1e-5, ffn=ffn,
                  mask_k_bias=True)
            for _ in range(depth))
        self.norm = nn.LayerNorm(embed_dim, eps=1e-5)
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # iBOT masking (vg3s.vfm.pretrain.ssl)
        # official init: CLS and storage tokens normal 0.02, mask token zero, timm Linear init
        nn.init.normal_(self.cls_token, std=0.02)
        if self.storage_tokens is not None:
            nn.init.normal_(self.storage_tokens, std=0.02)
        init_vit_weights_(self)

    def prepare_tokens(self, x: Tensor, masks: Tensor | None = None) -> tuple[Tensor, RopeTable]:
        h, w = x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size
        t = self.patch_embed(x)
        if masks is not None:  # iBOT: masked patch embeddings become the mask token
            t = torch.where(masks[..., None], self.mask_token.to(t.dtype)[None], t)
        prefix = [self.cls_token] + ([self.storage_tokens] if self.storage_tokens is not None else [])
        prefix_t = torch.cat(prefix, dim=1).expand(t.shape[0], -1, -1).to(t.dtype)
        return torch.cat((prefix_t, t), dim=1), self.rope_embed.table(h, w, self.num_prefix)


class DINOv3(EncoderVFM):
    """Frozen DINOv3: ``N = depth`` layers of ``[B, S, h*w, d]``, patch 16; width 512 by default (as DVGT)."""

    default_width = 512
    layout = CheckpointLayout("DINOv3", prefix="", dropped=("local_cls_norm.", "cls_norm."),
                              files="dinov3_vitl16_pretrain_lvd1689m-8aa4cbdd.pth, gated at ai.meta.com/dinov3")


def dinov3(variant: str, embed_dim: int, depth: int, num_heads: int, *, ffn_ratio: float = 4.0, ffn: str = "mlp",
           frozen: bool = True, compute_dtype: str = "auto") -> DINOv3:
    """The shared DINOv3 builder (random weights); the variant functions below fix its sizes."""
    vit = DINOv3ViT(embed_dim=embed_dim, depth=depth, num_heads=num_heads, ffn_ratio=ffn_ratio, ffn=ffn)
    return DINOv3(vit, variant=variant, frozen=frozen, compute_dtype=compute_dtype)


def dinov3_tiny(**kw: Any) -> DINOv3:
    """CPU demo size: width 64, 4 blocks, 4 heads, 4 storage tokens (~0.2M parameters)."""
    return dinov3("tiny", 64, 4, 4, **kw)


def dinov3_deep(**kw: Any) -> DINOv3:
    """CPU demo size with N = 12: width 64, 12 blocks, 4 heads, 4 storage tokens (~0.7M parameters)."""
    return dinov3("deep", 64, 12, 4, **kw)


def dinov3_small(**kw: Any) -> DINOv3:
    """CPU test size: width 128, 12 blocks (N = 12), 4 heads, 4 storage tokens (~2.4M parameters)."""
    return dinov3("small", 128, 12, 4, **kw)


def dinov3_vits16(**kw: Any) -> DINOv3:
    """DINOv3 ViT-S/16 (384 wide, 12 blocks, 6 heads; 21.6M parameters)."""
    return dinov3("vits16", 384, 12, 6, **kw)


def dinov3_vits16plus(**kw: Any) -> DINOv3:
    """DINOv3 ViT-S+/16 (384 wide, 12 blocks, 6 heads, SwiGLU ratio 6)."""
    return dinov3("vits16plus", 384, 12, 6, ffn_ratio=6.0, ffn="swiglu", **kw)


def dinov3_vitb16(**kw: Any) -> DINOv3:
    """DINOv3 ViT-B/16 (768 wide, 12 blocks, 12 heads; 85.7M parameters)."""
    return dinov3("vitb16", 768, 12, 12, **kw)


def dinov3_vitl16(**kw: Any) -> DINOv3:
    """DINOv3 ViT-L/16 (1024 wide, 24 blocks, 16 heads; 303M parameters) -- the paper's VG3S-DINOv3."""
    return dinov3("vitl16", 1024, 24, 16, **kw)


def dinov3_vitl16plus(**kw: Any) -> DINOv3:
    """DINOv3 ViT-L+/16 (1024 wide, 24 blocks, 16 heads, SwiGLU ratio 6)."""
    return dinov3("vitl16plus", 1024, 24, 16, ffn_ratio=6.0, ffn="swiglu", **kw)


def dinov3_vith16plus(**kw: Any) -> DINOv3:
    """DINOv3 ViT-H+/16 (1280 wide, 32 blocks, 20 heads, SwiGLU ratio 6)."""
    return dinov3("vith16plus", 1280, 32, 20, ffn_ratio=6.0, ffn="swiglu", **kw)


def dinov3_vit7b16(**kw: Any) -> DINOv3:
    """DINOv3 ViT-7B/16 (4096 wide, 40 blocks, 32 heads, SwiGLU ratio 3 aligned to 64)."""
    return dinov3("vit7b16", 4096, 40, 32, ffn_ratio=3.0, ffn="swiglu64", **kw)


VARIANTS = {
    "tiny": dinov3_tiny, "deep": dinov3_deep, "small": dinov3_small, "vits16": dinov3_vits16,
    "vits16plus": dinov3_vits16plus, "vitb16": dinov3_vitb16, "vitl16": dinov3_vitl16, "vitl16plus": dinov3_vitl16plus,
    "vith16plus": dinov3_vith16plus, "vit7b16": dinov3_vit7b16,
}


def build_dinov3(variant: str = "vitl16", weights: str | None = None, frozen: bool = True,
                 compute_dtype: str = "auto", grad_checkpoint: bool = False) -> DINOv3:
    """Build a DINOv3 VFM from its config fields (``vg3s.vfm.configs.DINOv3Config``)."""
    return build_variant("DINOv3", VARIANTS, variant, weights, frozen, compute_dtype, grad_checkpoint)
