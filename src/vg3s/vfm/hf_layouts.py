"""The Hugging Face ``transformers`` layouts of DINOv2 and DINOv3, mapped onto the official key names.

``facebook/dinov2-*`` (``Dinov2Model``), ``facebook/dinov2-with-registers-*`` (``Dinov2WithRegistersModel``)
and ``facebook/dinov3-*`` (``DINOv3ViTModel``) store the same weights as the official checkpoints under other
names, with q / k / v as three linear layers. :func:`to_official` renames them and concatenates q, k, v into
the official ``qkv``; the result then goes through the same strict check as an official file. Both the names
on the Hub (what ``save_pretrained`` writes: ``attention.attention.query``, ``mlp.weights_in``, ``layer.N``)
and the module names of transformers 5 (``attention.q_proj``, ``mlp.gate_proj``, ``model.layer.N``) are read.

Derived buffers that transformers does not store are taken from the module (the strict shape check then
confirms the architecture): DINOv3's ``rope_embed.periods`` and ``attn.qkv.bias_mask``; DINOv3's key bias,
which transformers omits (``key_bias=False``), is zero as in the official files.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import torch
from torch import Tensor

__all__ = ["is_transformers_layout", "to_official"]

# (pattern, replacement) applied in order to each key; ``{q,k,v}`` keys are merged afterwards
_COMMON = [
    (r"^model\.layer\.", "layer."),  # transformers 5 module names of DINOv3
    (r"^(encoder\.)?layer\.(\d+)\.", r"blocks.\2."),
    (r"^embeddings\.cls_token$", "cls_token"),
    (r"^embeddings\.mask_token$", "mask_token"),
    (r"^embeddings\.position_embeddings$", "pos_embed"),
    (r"^embeddings\.patch_embeddings\.(projection\.)?(weight|bias)$", r"patch_embed.proj.\2"),
    (r"\.attention\.(attention\.)?(query|q_proj)\.", ".attn.q."),
    (r"\.attention\.(attention\.)?(key|k_proj)\.", ".attn.k."),
    (r"\.attention\.(attention\.)?(value|v_proj)\.", ".attn.v."),
    (r"\.attention\.(output\.dense|o_proj)\.", ".attn.proj."),
    (r"\.layer_scale(\d)\.lambda1$", r".ls\1.gamma"),
]
_DINOV2 = [
    (r"^embeddings\.register_tokens$", "register_tokens"),
    (r"^layernorm\.", "norm."),
    (r"\.mlp\.weights_in\.", ".mlp.w12."),  # fused SwiGLU (ViT-g): official w12 = [gate; up]
    (r"\.mlp\.(weights_out|down_proj)\.", ".mlp.w3."),
]
_DINOV3 = [
    (r"^embeddings\.register_tokens$", "storage_tokens"),
]
_DINOV3_GATED = [(r"\.mlp\.gate_proj\.", ".mlp.w1."), (r"\.mlp\.up_proj\.", ".mlp.w2."),
                 (r"\.mlp\.down_proj\.", ".mlp.w3.")]
_DINOV3_MLP = [(r"\.mlp\.up_proj\.", ".mlp.fc1."), (r"\.mlp\.down_proj\.", ".mlp.fc2.")]


def is_transformers_layout(state: Mapping[str, Tensor]) -> bool:
    """Whether ``state`` uses transformers' names (its patch embedding lives under ``embeddings.``)."""
    return any(k.startswith("embeddings.patch_embeddings.") for k in state)


def _rename(key: str, rules: list[tuple[str, str]]) -> str:
    for pattern, repl in rules:
        key = re.sub(pattern, repl, key)
    return key


def to_official(state: Mapping[str, Tensor], family: str, expected: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """``state`` in a transformers layout -> the official DINOv2 / DINOv3 keys.

    Args:
        family: ``"DINOv2"`` or ``"DINOv3"``.
        expected: the module's own state dict (for the derived buffers and the SwiGLU kind).

    Returns:
        the renamed state; keys that match no rule keep their name, so the strict check reports them.
    """
    gated = any(".mlp.gate_proj." in k for k in state)
    if family == "DINOv2":
        rules = _COMMON + _DINOV2
    else:
        rules = _COMMON + _DINOV3 + (_DINOV3_GATED if gated else _DINOV3_MLP)
    out: dict[str, Tensor] = {}
    parts: dict[str, dict[str, Tensor]] = {}  # "blocks.N.attn.qkv.weight" -> {"q": ..., "k": ..., "v": ...}
    swiglu: dict[str, dict[str, Tensor]] = {}  # DINOv2 with transformers 5 names: gate / up -> w12
    for key, value in state.items():
        name = _rename(key, rules)
        m = re.fullmatch(r"(blocks\.\d+\.attn)\.([qkv])\.(weight|bias)", name)
        g = re.fullmatch(r"(blocks\.\d+\.mlp)\.(gate_proj|up_proj)\.(weight|bias)", name)
        if m:
            parts.setdefault(f"{m[1]}.qkv.{m[3]}", {})[m[2]] = value
        elif g and family == "DINOv2":
            swiglu.setdefault(f"{g[1]}.w12.{g[3]}", {})[g[2]] = value
        elif name == "mask_token" and value.dim() == 3:  # transformers keeps DINOv3's as [1, 1, D]
            out[name] = value.reshape(1, -1)
        else:
            out[name] = value
    for name, qkv in parts.items():
        if name.endswith(".bias"):
            like = next(iter(qkv.values()))
            qkv = {p: qkv.get(p, torch.zeros_like(like)) for p in "qkv"}  # DINOv3: no key bias (official: masked)
        if set(qkv) != {"q", "k", "v"}:
            continue  # incomplete: left out, so the strict check reports the official key as missing
        out[name] = torch.cat([qkv["q"], qkv["k"], qkv["v"]], dim=0)
    for name, gu in swiglu.items():
        if set(gu) == {"gate_proj", "up_proj"}:
            out[name] = torch.cat([gu["gate_proj"], gu["up_proj"]], dim=0)
    for key, value in expected.items():  # derived buffers transformers does not store
        if key not in out and (key.endswith(".bias_mask") or key == "rope_embed.periods"):
            out[key] = value
    return out
