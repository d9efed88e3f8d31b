"""What the DINOv2 and DINOv3 vision transformers share: the block loop and the final norm.

A subclass builds the token sequence (``prepare_tokens``: patch embedding plus its special
tokens and position encoding); this class runs the blocks and applies the final LayerNorm to
the patch tokens, as the official ``forward_features(x)["x_norm_patchtokens"]`` and
``get_intermediate_layers(x, n=depth, norm=True)`` do (the norm is per token, so normalising
only the patch tokens gives the same values).
"""

from __future__ import annotations

from torch import Tensor, nn

from vg3s.vfm.layers.block import checkpointed_call
from vg3s.vfm.layers.rope import RopeTable

__all__ = ["ViTBackbone", "init_vit_weights_"]


def init_vit_weights_(module: nn.Module) -> None:
    """timm-style random init (truncated normal 0.02 for Linear weights, zero biases), as DINOv2 / DINOv3."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class ViTBackbone(nn.Module):
    """Base of the DINO ViTs. Subclasses set ``patch_embed``, ``blocks``, ``norm`` and ``num_prefix``.

    As a VFM encoder it maps normalised images ``[B, T, S, 3, H, W]`` to one layer per block
    of frame ``T - 1``: ``depth`` tensors ``[B, S, h*w, D]``.
    """

    #: the official DINO backbones see one image at a time
    temporal = False
    patch_size: int
    embed_dim: int
    num_prefix: int  # CLS + registers / storage tokens
    blocks: nn.ModuleList
    #: recompute each block in the backward pass (``vfm.grad_checkpoint``, a trained VFM only)
    grad_checkpointing: bool = False
    norm: nn.LayerNorm

    @property
    def num_layers(self) -> int:
        return len(self.blocks)

    @property
    def token_dims(self) -> tuple[int, ...]:
        return (self.embed_dim,) * self.num_layers

    def prepare_tokens(self, x: Tensor, masks: Tensor | None = None
                       ) -> tuple[Tensor, RopeTable | None]:  # pragma: no cover - abstract
        """``x [N, 3, H, W]`` -> tokens ``[N, num_prefix + h*w, D]`` and the RoPE table (or ``None``); the patch
        embeddings at ``masks [N, h*w]`` (bool) are replaced by ``mask_token`` (iBOT's masked-image training)."""
        raise NotImplementedError

    def forward_features(self, x: Tensor) -> Tensor:
        """Final-norm patch tokens ``[N, h*w, D]`` of normalised images ``x [N, 3, H, W]``."""
        t, rope = self.prepare_tokens(x)
        for blk in self.blocks:
            t = checkpointed_call(blk, t, rope, enabled=self.grad_checkpointing)
        return self.norm(t[:, self.num_prefix:])

    def intermediate_layers(self, x: Tensor) -> list[Tensor]:
        """The final-norm patch tokens after every block: ``depth`` tensors ``[N, h*w, D]``."""
        t, rope = self.prepare_tokens(x)
        out = []
        for blk in self.blocks:
            t = checkpointed_call(blk, t, rope, enabled=self.grad_checkpointing)
            out.append(self.norm(t[:, self.num_prefix:]))
        return out

    def forward(self, images: Tensor) -> list[Tensor]:
        b, _, s = images.shape[:3]
        layers = self.intermediate_layers(images[:, -1].flatten(0, 1))
        return [x.unflatten(0, (b, s)) for x in layers]
