"""VGGT (Wang et al. 2025) as a frozen VFM: the aggregator's 24 alternating-attention layers, ``D_V = 2d``.

Follows ``facebookresearch/vggt`` (``vggt/models/aggregator.py``, ``vggt/layers/*``, commit
44b3afb): ImageNet normalisation; a full DINOv2 ViT-L/14 with 4 registers as ``patch_embed``
(final-norm patch tokens; ``interpolate_antialias=True``, offset 0); per image the tokens
``[camera, 4 registers, patches]`` where the camera / register tokens have one slot for the
first view (the reference frame) and one for the others; then ``depth`` pairs of ``frame``
(per-image) and ``global`` (all views) blocks with qk-norm, LayerScale 0.01 and 2D RoPE
(frequency 100). Layer ``j`` = ``cat(frame_j, global_j)`` patch tokens ``[B, S, h*w, 2d]``
(the paper's ``B = {frame, global}``).

VGGT treats the surround cameras of one time step as its views: with ``T > 1`` frames only the
current one is encoded. Camera 0 (nuScenes FRONT) is the reference view.

Official weights: ``facebook/VGGT-1B`` ``model.pt`` / ``model.safetensors`` (non-commercial;
``VGGT-1B-Commercial`` under the VGGT License): the ``aggregator.`` keys are loaded, the
camera / depth / point / track heads are dropped.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from vg3s.vfm.aggregator import NUM_REGISTERS, AggregatorBase, aa_blocks, alternating_attention, slot_tokens
from vg3s.vfm.base import EncoderVFM, build_variant
from vg3s.vfm.dinov2 import DINOv2ViT
from vg3s.vfm.layers import VGGTRope2D
from vg3s.vfm.loading import CheckpointLayout

__all__ = ["VGGTAggregator", "VGGT", "vggt_model", "build_vggt", "VARIANTS",
           "vggt_tiny", "vggt_deep", "vggt_small", "vggt_1b"]

class VGGTAggregator(AggregatorBase):
    """The VGGT aggregator with the official attribute names.

    Args:
        embed_dim / depth / num_heads: sizes of the DINOv2 ``patch_embed`` and of the AA blocks
            (VGGT-1B: 1024 / 24 / 16 for both).
        img_size: the size ``patch_embed.pos_embed`` was trained for (518).
    """

    temporal = False
    num_kinds = 2

    def __init__(self, *, embed_dim: int = 1024, depth: int = 24, num_heads: int = 16, patch_size: int = 14,
                 img_size: int = 518) -> None:
        super().__init__()
        self.patch_size, self.embed_dim, self.depth = patch_size, embed_dim, depth
        self.patch_embed = DINOv2ViT(embed_dim=embed_dim, depth=depth, num_heads=num_heads, patch_size=patch_size,
                                     num_register_tokens=NUM_REGISTERS, img_size=img_size,
                                     interpolate_antialias=True, interpolate_offset=0.0, init_values=1.0)
        self.rope = VGGTRope2D(embed_dim // num_heads, frequency=100.0)
        self.frame_blocks = aa_blocks(depth, embed_dim, num_heads)
        self.global_blocks = aa_blocks(depth, embed_dim, num_heads)
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, NUM_REGISTERS, embed_dim) * 1e-6)
        self.patch_start_idx = 1 + NUM_REGISTERS

    def forward(self, images: Tensor) -> list[Tensor]:
        """Normalised ``images [B, 1, S, 3, H, W]`` -> ``depth`` layers ``[B, S, h*w, 2C]``."""
        b, _, s, _, hh, ww = images.shape
        h, w = hh // self.patch_size, ww // self.patch_size
        patches = self.patch_embed.forward_features(images[:, -1].flatten(0, 1))  # [B*S, h*w, C]
        special = torch.cat((slot_tokens(self.camera_token, b, s, 1), slot_tokens(self.register_token, b, s, 1)), 1)
        tokens = torch.cat((special.to(patches.dtype), patches), dim=1).unflatten(0, (b, 1, s))
        rope = self.rope.table(h, w, self.patch_start_idx, device=images.device)
        return alternating_attention(tokens, [("image", self.frame_blocks), ("view", self.global_blocks)], rope,
                                     order=(0, 1), num_prefix=self.patch_start_idx,
                                     checkpointed=self.grad_checkpointing)


class VGGT(EncoderVFM):
    """Frozen VGGT aggregator: ``N = depth`` layers of ``[B, S, h*w, 2d]``, patch 14, trained at 518 px."""

    default_width = 518
    layout = CheckpointLayout("VGGT", prefix="aggregator.",
                              dropped=("camera_head.", "depth_head.", "point_head.", "track_head."),
                              files="facebook/VGGT-1B model.pt or model.safetensors")


def vggt_model(cls: type[EncoderVFM], variant: str, embed_dim: int, depth: int, num_heads: int, *,
               img_size: int = 518, frozen: bool = True, compute_dtype: str = "auto") -> EncoderVFM:
    """The shared VGGT-architecture builder (random weights), also used by DGGT through ``cls``."""
    agg = VGGTAggregator(embed_dim=embed_dim, depth=depth, num_heads=num_heads, img_size=img_size)
    return cls(agg, variant=variant, frozen=frozen, compute_dtype=compute_dtype)


def vggt_tiny(**kw: Any) -> VGGT:
    """CPU demo size: width 64, 4 heads, 4 DINO + 4 x 2 AA blocks (N = 4; ~0.6M parameters)."""
    return vggt_model(VGGT, "tiny", 64, 4, 4, img_size=224, **kw)


def vggt_deep(**kw: Any) -> VGGT:
    """CPU demo size with the official depth pattern: width 64, 4 heads, 12 DINO + 12 x 2 AA blocks (N = 12, so
    K = 1, 2, 3, 4, 6, 12 HGFA groups all divide it; ~1.9M parameters)."""
    return vggt_model(VGGT, "deep", 64, 12, 4, img_size=224, **kw)


def vggt_small(**kw: Any) -> VGGT:
    """CPU test size: width 128, 4 heads, 12 DINO + 12 x 2 AA blocks (N = 12; ~7.3M parameters)."""
    return vggt_model(VGGT, "small", 128, 12, 4, img_size=224, **kw)


def vggt_1b(**kw: Any) -> VGGT:
    """VGGT-1B's aggregator: ViT-L/14-reg4 + 24 x 2 AA blocks, width 1024, 16 heads (909M parameters)."""
    return vggt_model(VGGT, "vggt-1b", 1024, 24, 16, **kw)


VARIANTS = {"tiny": vggt_tiny, "deep": vggt_deep, "small": vggt_small, "vggt-1b": vggt_1b}


def build_vggt(variant: str = "vggt-1b", weights: str | None = None, frozen: bool = True,
               compute_dtype: str = "auto", grad_checkpoint: bool = False) -> VGGT:
    """Build a VGGT VFM from its config fields (``vg3s.vfm.configs.VGGTConfig``)."""
    return build_variant("VGGT", VARIANTS, variant, weights, frozen, compute_dtype, grad_checkpoint)
