"""``torch.compile`` of HGFA (``train.compile``): TATR's dropout custom op traces through its fake into the graphs,
and the compiled forward + backward equals the eager one."""

from __future__ import annotations

import pytest
import torch
from torch._dynamo.backends.debugging import aot_eager

from vg3s.adapters.configs import HGFAConfig
from vg3s.adapters.hgfa import build_hgfa
from vg3s.testing import random_tokens, small_spec

pytestmark = pytest.mark.slow

SPEC = small_spec(num_layers=4, dim=16, grid=(3, 5))


def test_compiled_hgfa_runs_the_dropout_op_and_matches_eager() -> None:
    torch.manual_seed(0)
    demo = HGFAConfig.presets["demo"]
    model = build_hgfa(SPEC, 8, **{**demo, "groups": 2, "hidden_dims_schedule": [8, 8, 8, 8]}).train()
    assert model.plan.tatr and model.plan.dropout > 0  # train mode: TATR's dropouts run
    tokens = random_tokens(SPEC, batch=1, cameras=2)
    for layer in tokens.layers:
        layer.requires_grad_(True)
    graphs: list[torch.fx.GraphModule] = []

    def backend(gm: torch.fx.GraphModule, example_inputs):
        graphs.append(gm)
        return aot_eager(gm, example_inputs)

    def run(fn) -> list[torch.Tensor]:
        torch.manual_seed(1)  # the same dropout seeds
        loss = sum((lv * torch.linspace(0, 1, lv.shape[-1])).sum() for lv in fn(tokens).levels)
        return [loss, *torch.autograd.grad(loss, [*model.parameters(), *tokens.layers])]

    want = run(model)
    got = run(torch.compile(model, backend=backend, fullgraph=False))
    traced = {str(n.target) for gm in graphs for n in gm.graph.nodes if n.op == "call_function"}
    assert "vg3s.dropout.default" in traced, traced
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
