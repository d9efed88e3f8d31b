"""The decoder's small layers: the batched anchor encoder equals the per-part MLPs it stands for."""

from __future__ import annotations

import torch

from vg3s.occupancy.anchors import OPA, ROT, SCALE, SEM, XYZ
from vg3s.occupancy.layers import AnchorEncoder


def test_anchor_encoder_equals_its_part_mlps_summed() -> None:
    torch.manual_seed(0)
    enc = AnchorEncoder(32, 17)
    for p in enc.parameters():  # off the default init, so every LayerNorm's affine map matters
        torch.nn.init.normal_(p, std=0.3)
    x = torch.randn(2, 50, 28, requires_grad=True)
    reference = enc.output(sum(mlp(x[..., s]) for mlp, s in zip(enc.parts, (XYZ, SCALE, ROT, OPA, SEM))))
    out = enc(x)
    torch.testing.assert_close(out, reference, rtol=1e-5, atol=1e-5)
    params = [x, *enc.parameters()]
    for got, want in zip(torch.autograd.grad(out.square().sum(), params),
                         torch.autograd.grad(reference.square().sum(), params)):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
