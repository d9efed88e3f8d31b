"""The shared building blocks against the official formulas."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from vg3s.vfm.layers import Attention, DINOv3Rope, LinearKMaskedBias, SwiGLUFFN, VGGTRope2D, apply_rope, make_ffn
from vg3s.vfm.layers.linear import ACTIVATIONS, fused_linears, fused_path, linear_act


def _official_vggt_rope(x: torch.Tensor, pos: torch.Tensor, freq: float = 100.0) -> torch.Tensor:
    """VGGT's RotaryPositionEmbedding2D written out per the reference: y on the first half, x on the second."""
    d = x.shape[-1] // 2
    inv = 1.0 / freq ** (torch.arange(0, d, 2).float() / d)
    out = []
    for half, p in zip(x.chunk(2, dim=-1), (pos[:, 0], pos[:, 1])):
        ang = p.float()[:, None] * inv
        ang = torch.cat((ang, ang), dim=-1)
        a, b = half.chunk(2, dim=-1)
        out.append(half * ang.cos() + torch.cat((-b, a), dim=-1) * ang.sin())
    return torch.cat(out, dim=-1)


def test_vggt_rope_matches_reference_formula_and_leaves_special_tokens():
    h, w, prefix, dh = 3, 4, 5, 16
    x = torch.randn(2, 4, prefix + h * w, dh)
    got = apply_rope(x, VGGTRope2D(dh).table(h, w, prefix))
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    pos = torch.cat((torch.zeros(prefix, 2), torch.stack((ys.flatten(), xs.flatten()), -1) + 1.0))
    want = _official_vggt_rope(x, pos)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got[:, :, :prefix], x[:, :, :prefix])  # position (0, 0) = identity


def test_rope_scores_depend_only_on_relative_position():
    """q.k after RoPE is a function of the position difference (the point of RoPE)."""
    rope = DINOv3Rope(16)
    sin, cos = rope.table(1, 8, 0)
    q, k = torch.randn(16), torch.randn(16)
    qs, ks = apply_rope(q.expand(8, 16), (sin, cos)), apply_rope(k.expand(8, 16), (sin, cos))
    assert torch.allclose((qs[3] * ks[1]).sum(), (qs[5] * ks[3]).sum(), atol=1e-4)
    assert torch.allclose(qs.norm(dim=-1), q.norm().expand(8), atol=1e-4)  # a rotation


def test_dinov3_rope_periods_and_angles():
    rope = DINOv3Rope(64, base=100.0)
    k = torch.arange(16, dtype=torch.float32)
    torch.testing.assert_close(rope.periods, 100.0 ** (2 * k / 32))
    sin, cos = rope.table(2, 3, 5)
    assert sin.shape == (5 + 6, 1, 32)  # one half of the official [N, 64] table (its halves are equal)
    assert torch.all(sin[:5] == 0) and torch.all(cos[:5] == 1)
    # token (row 0, col 2): coordinates ((0.5 / 2) * 2 - 1, (2.5 / 3) * 2 - 1)
    cy, cx = -0.5, 2.5 / 3 * 2 - 1
    want = torch.cat([2 * math.pi * cy / rope.periods, 2 * math.pi * cx / rope.periods])
    torch.testing.assert_close(sin[5 + 2, 0], want.sin(), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="divisible by 4"):
        DINOv3Rope(18)


def test_attention_equals_softmax_attention_with_qk_norm():
    torch.manual_seed(0)
    attn = Attention(32, 4, qk_norm=True).eval()
    x = torch.randn(2, 7, 32)
    q, k, v = attn.qkv(x).view(2, 7, 3, 4, 8).permute(2, 0, 3, 1, 4)
    q, k = F.layer_norm(q, (8,)), F.layer_norm(k, (8,))  # fresh LayerNorm: unit weight, zero bias
    a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(8), dim=-1) @ v
    want = attn.proj(a.transpose(1, 2).reshape(2, 7, 32))
    torch.testing.assert_close(attn(x), want, rtol=1e-5, atol=1e-5)


def test_masked_k_bias_zeroes_only_the_key_bias():
    lin = LinearKMaskedBias(4, 12)
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.fill_(1.0)
    out = lin(torch.zeros(1, 4))[0]
    assert out.tolist() == [1.0] * 4 + [0.0] * 4 + [1.0] * 4
    assert "bias_mask" in lin.state_dict()


@pytest.mark.parametrize(("dim", "ratio", "kind", "hidden"), [
    (1536, 4.0, "swiglufused", 4096),  # DINOv2 ViT-g/14: w12 is 2 x 4096 wide
    (384, 6.0, "swiglu", 1536),  # DINOv3 ViT-S+/16
    (4096, 3.0, "swiglu64", 8192),  # DINOv3 7B
])
def test_swiglu_hidden_width_follows_the_official_rounding(dim, ratio, kind, hidden):
    ffn = make_ffn(kind, dim, ratio)
    assert isinstance(ffn, SwiGLUFFN)
    assert ffn.w3.in_features == hidden
    names = {n.split(".")[0] for n, _ in ffn.named_parameters()}
    assert names == ({"w12", "w3"} if kind == "swiglufused" else {"w1", "w2", "w3"})
    with pytest.raises(ValueError, match="unknown FFN kind"):
        make_ffn("geglu", dim, ratio)


def test_mlp_gelu_in_place_without_autograd_matches_the_graph_path():
    """Frozen VFMs run the GELU in place; the result must equal ``fc2(gelu(fc1(x)))`` and keep ``x`` intact."""
    torch.manual_seed(0)
    mlp = make_ffn("mlp", 16, 4.0)
    x = torch.randn(3, 5, 16)
    x0 = x.clone()
    expected = mlp.fc2(F.gelu(mlp.fc1(x)))
    with torch.no_grad():
        got = mlp(x)
    torch.testing.assert_close(got, expected.detach())
    torch.testing.assert_close(x, x0)
    y = mlp(x.requires_grad_())  # with autograd: the out-of-place GELU, gradients flow
    y.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


needs_onednn = pytest.mark.skipif(not (torch.backends.mkldnn.is_available()
                                      and torch.ops.mkldnn._is_mkldnn_bf16_supported()),
                                  reason="no oneDNN bf16 kernels (no oneDNN, or a CPU without AVX-512 bf16)")


def _bf16_linear(cls: type[nn.Linear] = nn.Linear) -> nn.Linear:
    torch.manual_seed(0)
    lin = cls(64, 96)
    with torch.no_grad():
        lin.bias.uniform_(-1.0, 1.0)
    return lin.to(torch.bfloat16)


@needs_onednn
@pytest.mark.parametrize("act", ACTIVATIONS)
@pytest.mark.parametrize("cls", [nn.Linear, LinearKMaskedBias])
@pytest.mark.parametrize("input_dtype", [torch.float32, torch.bfloat16])
def test_linear_act_fused_path_matches_the_float32_formula(act, cls, input_dtype):
    """The frozen bf16 fast path: bias (masked for DINOv3's qkv) and activation fused, one bf16 rounding."""
    lin = _bf16_linear(cls)
    x = torch.randn(2, 37, 64, generator=torch.Generator().manual_seed(1))
    bias = lin.bias.float() * (lin.bias_mask if cls is LinearKMaskedBias else 1.0)
    ref = F.linear(x.bfloat16().float(), lin.weight.float(), bias)
    ref = {"none": ref, "gelu": F.gelu(ref), "silu": F.silu(ref)}[act]
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):
        assert fused_path(lin, x.to(input_dtype))
        got = linear_act(lin, x.to(input_dtype), act)
        unfused = {"none": lambda y: y, "gelu": F.gelu, "silu": F.silu}[act](lin(x.to(input_dtype)))
    assert got.dtype == torch.bfloat16 and got.shape == (2, 37, 96)
    torch.testing.assert_close(got.float(), ref, rtol=1e-2, atol=1e-2)  # bf16 output rounding
    torch.testing.assert_close(got.float(), unfused.float(), rtol=2e-2, atol=2e-2)
    if cls is LinearKMaskedBias and act == "none":  # the key third carries no bias
        no_bias = F.linear(x.bfloat16().float(), lin.weight.float())[..., 32:64]
        torch.testing.assert_close(got[..., 32:64].float(), no_bias, rtol=1e-2, atol=1e-2)


@needs_onednn
def test_linear_act_keeps_the_module_path_for_training_float32_and_uncast_inputs():
    lin = _bf16_linear()
    x = torch.randn(3, 64)
    assert not fused_path(lin, x)  # float32 input, no autocast: F.linear would refuse it too
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):
        assert not fused_path(lin, x.double())  # autocast does not cast float64: F.linear raises, so must we
    with torch.autocast("cpu", torch.bfloat16):
        assert not fused_path(lin, x.requires_grad_())  # autograd needs the graph path
        y = linear_act(lin, x, "gelu")
        y.float().sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    frozen_w = _bf16_linear()
    frozen_w.weight.requires_grad_(False)  # a trainable bias on a frozen weight still gets its gradient
    with torch.autocast("cpu", torch.bfloat16):
        assert not fused_path(frozen_w, x.detach())
        linear_act(frozen_w, x.detach(), "gelu").float().sum().backward()
    assert frozen_w.bias.grad is not None and frozen_w.bias.grad.abs().sum() > 0
    hooked = _bf16_linear()
    hooked.register_forward_hook(lambda m, i, o: o * 0)
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):
        assert not fused_path(hooked, x.detach())  # hooks run: the module path
        assert linear_act(hooked, x.detach()).abs().sum() == 0
    fp32 = nn.Linear(64, 96)
    with torch.no_grad():
        assert not fused_path(fp32, x)
        torch.testing.assert_close(linear_act(fp32, x, "silu"), F.silu(fp32(x)))
    with pytest.raises(ValueError, match="unknown activation 'tanh'"):
        linear_act(fp32, x, "tanh")
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):
        with fused_linears(False):  # the switch the benchmark's A/B uses
            assert not fused_path(lin, x.detach())
        assert fused_path(lin, x.detach())


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_rope_no_graph_fast_path_equals_the_graph_path(dtype):
    """Frozen VFMs rotate into a preallocated output; the autograd path must give the same values."""
    x = torch.randn(2, 3, 10, 16, generator=torch.Generator().manual_seed(0)).to(dtype)
    table = VGGTRope2D(16).table(2, 4, 2)  # 2 special tokens + a 2 x 4 patch grid
    with torch.no_grad():
        fast = apply_rope(x, table)
    xg = x.clone().requires_grad_()
    slow = apply_rope(xg, table)
    tol = {"rtol": 1e-6, "atol": 1e-6} if dtype == torch.float32 else {"rtol": 2e-2, "atol": 2e-2}
    torch.testing.assert_close(fast, slow.detach(), **tol)
    torch.testing.assert_close(fast[..., :2, :], x[..., :2, :])  # special tokens unrotated
    slow.float().square().sum().backward()
    torch.testing.assert_close(xg.grad.float(), 2 * x.float(), rtol=3e-2, atol=3e-2)  # a rotation keeps norms
