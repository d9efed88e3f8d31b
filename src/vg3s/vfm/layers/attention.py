"""Multi-head self-attention shared by every ViT / alternating-attention block here.

One implementation covers the three official variants: VGGT's ``Attention`` (qk-norm with
``nn.LayerNorm(D_head)`` and 2D RoPE), DINOv2's (neither) and DINOv3's ``SelfAttention`` (RoPE
and the masked K bias). Checkpoint keys: ``qkv``, ``q_norm``, ``k_norm``, ``proj`` and, for
DINOv3, the persistent buffer ``qkv.bias_mask``. The product runs in
``F.scaled_dot_product_attention`` (flash kernel on CPU / CUDA); the projections go through
:func:`~vg3s.vfm.layers.linear.linear_act` (the fused-bias inference path of frozen bf16 VFMs).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from vg3s.vfm.layers.linear import LinearKMaskedBias, linear_act
from vg3s.vfm.layers.rope import RopeTable, apply_rope

__all__ = ["Attention"]


class Attention(nn.Module):
    """``[B, N, D] -> [B, N, D]`` self-attention over all ``N`` tokens.

    Args:
        dim: token width ``D``; ``num_heads`` must divide it.
        qk_norm: LayerNorm over each head's queries and keys (VGGT / DVGT blocks).
        mask_k_bias: DINOv3's key-bias mask on the qkv projection.
    """

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True, proj_bias: bool = True,
                 qk_norm: bool = False, mask_k_bias: bool = False) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"attention width {dim} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        linear = LinearKMaskedBias if mask_k_bias else nn.Linear
        self.qkv = linear(dim, 3 * dim, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: Tensor, rope: RopeTable | None = None) -> Tensor:
        """``x [B, N, D]``; ``rope`` tables ``[N, C, D_head / C]`` or ``None``."""
        b, n, d = x.shape
        q, k, v = linear_act(self.qkv, x).view(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        # one dtype for SDPA (qk-norm may leave q, k in float32 under CUDA autocast), and dense
        # [B, H, N, D_head] operands: the CPU flash kernel is ~20 % slower on the strided qkv views
        q, k, v = (t.to(v.dtype).contiguous() for t in (q, k, v))
        x = F.scaled_dot_product_attention(q, k, v)
        return linear_act(self.proj, x.transpose(1, 2).reshape(b, n, d))
