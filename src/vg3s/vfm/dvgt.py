"""DVGT-1 (Zuo et al. 2025) as a frozen VFM: 24 layers of three attention kinds, ``D_V = 3d``.

Follows ``wzzheng/DVGT`` (``dvgt/models/backbones/dvgt1_aggregator.py``): ImageNet
normalisation; a full DINOv3 ViT-L/16 as ``patch_embed`` (final-norm patch tokens); a learned
``temporal_pos_embed`` (up to 48 frames) added to the patch tokens by frame index; per image
``[ego pose token, 4 registers, patches]`` where slot 0 of both special tokens goes to every
view of the first frame and slot 1 to the other frames; then ``depth`` triples of
``intra_view`` (per image), ``cross_view`` (all views of a frame) and ``cross_frame`` (one
camera over the frames) blocks, built like VGGT's (qk-norm, LayerScale 0.01, 2D RoPE with
frequency 100 over the per-image grid). Layer ``j`` is the official concatenation
``cat(cross_frame_j, cross_view_j, intra_view_j)`` of the current frame's patch tokens,
``[B, S, h*w, 3d]`` (the paper's ``B = {frame, global, temporal}``).

Unlike VGGT, DVGT attends over all ``T`` input frames (nuScenes at 2 Hz in the official setup;
DVGT-1 is evaluated with up to 24 frames) and returns the tokens of the last one. ``T`` is
``data.num_frames`` (default 1): the loader gives the current key frame and the ``T - 1`` before it.

Official weights: ``RainyNight/DVGT-1`` ``dvgt1.pt`` (plain or ``{"model": ...}``): the
``aggregator.`` keys are loaded, the ego-pose and point heads are dropped.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from vg3s.interfaces import ContractError
from vg3s.vfm.aggregator import NUM_REGISTERS, AggregatorBase, aa_blocks, alternating_attention, slot_tokens
from vg3s.vfm.base import EncoderVFM, build_variant
from vg3s.vfm.dinov3 import DINOv3ViT
from vg3s.vfm.layers import VGGTRope2D
from vg3s.vfm.loading import CheckpointLayout

__all__ = ["DVGTAggregator", "DVGT", "dvgt_model", "build_dvgt", "VARIANTS", "dvgt_tiny", "dvgt_deep", "dvgt_small",
           "dvgt_1"]


class DVGTAggregator(AggregatorBase):
    """The DVGT-1 aggregator with the official attribute names.

    Args:
        embed_dim / depth / num_heads: sizes of the DINOv3 ``patch_embed`` and of the AA blocks
            (DVGT-1: 1024 / 24 / 16).
        max_frames: rows of ``temporal_pos_embed`` (48), the most frames one forward accepts.
    """

    temporal = True
    num_kinds = 3

    def __init__(self, *, embed_dim: int = 1024, depth: int = 24, num_heads: int = 16, patch_size: int = 16,
                 max_frames: int = 48) -> None:
        super().__init__()
        self.patch_size, self.embed_dim, self.depth, self.max_frames = patch_size, embed_dim, depth, max_frames
        self.patch_embed = DINOv3ViT(embed_dim=embed_dim, depth=depth, num_heads=num_heads, patch_size=patch_size)
        self.rope = VGGTRope2D(embed_dim // num_heads, frequency=100.0)
        self.intra_view_blocks = aa_blocks(depth, embed_dim, num_heads)
        self.cross_view_blocks = aa_blocks(depth, embed_dim, num_heads)
        self.cross_frame_blocks = aa_blocks(depth, embed_dim, num_heads)
        self.register_token = nn.Parameter(torch.randn(1, 2, NUM_REGISTERS, embed_dim) * 1e-6)
        self.ego_pose_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-6)
        self.temporal_pos_embed = nn.Parameter(torch.randn(1, max_frames, embed_dim) * 1e-6)
        self.patch_start_idx = 1 + NUM_REGISTERS

    def forward(self, images: Tensor) -> list[Tensor]:
        """Normalised ``images [B, T, V, 3, H, W]`` -> ``depth`` layers ``[B, V, h*w, 3C]`` of frame ``T - 1``."""
        b, t, v, _, hh, ww = images.shape
        if t > self.max_frames:
            raise ContractError(f"DVGT takes at most {self.max_frames} frames per sample (its temporal_pos_embed), "
                                f"got T={t}; set data.num_frames to at most {self.max_frames}")
        h, w = hh // self.patch_size, ww // self.patch_size
        patches = self.patch_embed.forward_features(images.flatten(0, 2)).unflatten(0, (b, t, v))
        patches = (patches + self.temporal_pos_embed[:, :t, None, None, :]).flatten(0, 2)  # [B*T*V, h*w, C]
        special = torch.cat((slot_tokens(self.ego_pose_token, b, t * v, v),
                             slot_tokens(self.register_token, b, t * v, v)), dim=1)
        tokens = torch.cat((special.to(patches.dtype), patches), dim=1).unflatten(0, (b, t, v))
        rope = self.rope.table(h, w, self.patch_start_idx, device=images.device)
        stages = [("image", self.intra_view_blocks), ("view", self.cross_view_blocks),
                  ("time", self.cross_frame_blocks)]
        return alternating_attention(tokens, stages, rope, order=(2, 1, 0), num_prefix=self.patch_start_idx,
                                     checkpointed=self.grad_checkpointing)


class DVGT(EncoderVFM):
    """Frozen DVGT-1 aggregator: ``N = depth`` layers of ``[B, S, h*w, 3d]``, patch 16, trained at 512 px wide."""

    default_width = 512
    layout = CheckpointLayout("DVGT", prefix="aggregator.", dropped=("ego_pose_head.", "point_head."),
                              files="huggingface.co/RainyNight/DVGT-1 dvgt1.pt")


def dvgt_model(variant: str, embed_dim: int, depth: int, num_heads: int, *, frozen: bool = True,
               compute_dtype: str = "auto") -> DVGT:
    """The shared DVGT-1-architecture builder (random weights)."""
    agg = DVGTAggregator(embed_dim=embed_dim, depth=depth, num_heads=num_heads)
    return DVGT(agg, variant=variant, frozen=frozen, compute_dtype=compute_dtype)


def dvgt_tiny(**kw: Any) -> DVGT:
    """CPU demo size: width 64, 4 heads, 4 DINOv3 + 4 x 3 AA blocks (N = 4; ~0.9M parameters)."""
    return dvgt_model("tiny", 64, 4, 4, **kw)


def dvgt_deep(**kw: Any) -> DVGT:
    """CPU demo size with N = 12: width 64, 4 heads, 12 DINOv3 + 12 x 3 AA blocks (~2.5M parameters)."""
    return dvgt_model("deep", 64, 12, 4, **kw)


def dvgt_small(**kw: Any) -> DVGT:
    """CPU test size: width 128, 4 heads, 12 DINOv3 + 12 x 3 AA blocks (N = 12; ~9.6M parameters)."""
    return dvgt_model("small", 128, 12, 4, **kw)


def dvgt_1(**kw: Any) -> DVGT:
    """DVGT-1's aggregator: DINOv3 ViT-L/16 + 24 x 3 AA blocks, width 1024, 16 heads (1.21B parameters)."""
    return dvgt_model("dvgt-1", 1024, 24, 16, **kw)


VARIANTS = {"tiny": dvgt_tiny, "deep": dvgt_deep, "small": dvgt_small, "dvgt-1": dvgt_1}


def build_dvgt(variant: str = "dvgt-1", weights: str | None = None, frozen: bool = True,
               compute_dtype: str = "auto", grad_checkpoint: bool = False) -> DVGT:
    """Build a DVGT VFM from its config fields (``vg3s.vfm.configs.DVGTConfig``)."""
    return build_variant("DVGT", VARIANTS, variant, weights, frozen, compute_dtype, grad_checkpoint)
