"""DGGT (Xiaomi Research, 2025) as a frozen VFM: VGGT's aggregator with DGGT's weights, ``D_V = 2d``.

DGGT (``xiaomi-research/dggt``, ``dggt/models/aggregator.py``) is a VGGT fork fine-tuned on
driving data; its aggregator is VGGT's module for module (DINOv2 ViT-L/14-reg4 ``patch_embed``,
``frame_blocks`` / ``global_blocks``, 518 px, patch 14), so this plugin reuses
:class:`~vg3s.vfm.vggt.VGGTAggregator`. Layer ``j`` is VGGT's ``cat(frame_j, global_j)`` (the
paper's ``B = {frame, global}``), i.e. DGGT's ``output_list``; its extra 3072-wide
``output_list_with_tokens`` feeds only DGGT's Gaussian head and is not reproduced.

Official weights: ``model_latest_waymo.pt`` (a plain state dict saved from
``model.module.state_dict()``): the ``aggregator.`` keys are loaded; the camera, point, depth,
track, Gaussian, instance and semantic heads and the sky model are dropped.
"""

from __future__ import annotations

from typing import Any

from vg3s.vfm.base import EncoderVFM, build_variant
from vg3s.vfm.loading import CheckpointLayout
from vg3s.vfm.vggt import vggt_model

__all__ = ["DGGT", "build_dggt", "VARIANTS", "dggt_tiny", "dggt_deep", "dggt_small", "dggt_base"]


class DGGT(EncoderVFM):
    """Frozen DGGT aggregator: ``N = depth`` layers of ``[B, S, h*w, 2d]``, patch 14, trained at 518 px."""

    default_width = 518
    layout = CheckpointLayout(
        "DGGT", prefix="aggregator.",
        dropped=("camera_head.", "point_head.", "depth_head.", "track_head.", "gs_head.", "instance_head.",
                 "semantic_head.", "sky_model."),
        files="huggingface.co/xiaomi-research/dggt model_latest_waymo.pt")


def dggt_tiny(**kw: Any) -> DGGT:
    """CPU demo size: the VGGT ``tiny`` architecture (width 64, N = 4) under DGGT's checkpoint layout."""
    return vggt_model(DGGT, "tiny", 64, 4, 4, img_size=224, **kw)


def dggt_deep(**kw: Any) -> DGGT:
    """CPU demo size, N = 12: the VGGT ``deep`` architecture (width 64) under DGGT's checkpoint layout."""
    return vggt_model(DGGT, "deep", 64, 12, 4, img_size=224, **kw)


def dggt_small(**kw: Any) -> DGGT:
    """CPU test size: the VGGT ``small`` architecture (width 128, N = 12) under DGGT's checkpoint layout."""
    return vggt_model(DGGT, "small", 128, 12, 4, img_size=224, **kw)


def dggt_base(**kw: Any) -> DGGT:
    """The released DGGT: VGGT-1B's aggregator (width 1024, 24 x 2 AA blocks, 909M parameters)."""
    return vggt_model(DGGT, "dggt", 1024, 24, 16, **kw)


VARIANTS = {"tiny": dggt_tiny, "deep": dggt_deep, "small": dggt_small, "dggt": dggt_base}


def build_dggt(variant: str = "dggt", weights: str | None = None, frozen: bool = True,
               compute_dtype: str = "auto", grad_checkpoint: bool = False) -> DGGT:
    """Build a DGGT VFM from its config fields (``vg3s.vfm.configs.DGGTConfig``)."""
    return build_variant("DGGT", VARIANTS, variant, weights, frozen, compute_dtype, grad_checkpoint)
