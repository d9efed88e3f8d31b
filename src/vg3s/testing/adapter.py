"""The adapter conformance check: :func:`check_adapter`, and the small specs and random tokens adapter tests use."""

from __future__ import annotations

from collections.abc import Callable

import torch

from vg3s.interfaces import Adapter, FeaturePyramid, PyramidSpec, VFMSpec, VFMTokens

from .report import Checker, describe, tokens_text

__all__ = ["check_adapter", "small_spec", "random_tokens"]


def small_spec(num_layers: int = 8, dim: int = 32, grid: tuple[int, int] = (4, 8), stride: int = 14) -> VFMSpec:
    """A small ViT-like spec for adapter tests (all layers share grid and dim)."""
    h, w = grid
    return VFMSpec(num_layers, (dim,) * num_layers, (grid,) * num_layers, (stride,) * num_layers,
                   (h * stride, w * stride))


def random_tokens(spec: VFMSpec, batch: int = 2, cameras: int = 2, seed: int = 0) -> VFMTokens:
    """Random tokens laid out as ``spec``."""
    g = torch.Generator().manual_seed(seed)
    layers = [torch.randn(batch, cameras, h * w, d, generator=g) for d, (h, w) in zip(spec.token_dims, spec.grids)]
    return VFMTokens(layers, [tuple(x) for x in spec.grids], list(spec.strides), spec.image_size)


def _wrong_specs(spec: VFMSpec) -> list[tuple[str, VFMSpec]]:
    """Token layouts an adapter built for ``spec`` must reject: another width, one layer fewer, another grid."""
    out = [("tokens of the wrong width", VFMSpec(spec.num_layers, tuple(d + 1 for d in spec.token_dims), spec.grids,
                                                 spec.strides, spec.image_size))]
    if spec.num_layers > 1:
        n = spec.num_layers - 1
        out.append(("one token layer too few", VFMSpec(n, spec.token_dims[:n], spec.grids[:n], spec.strides[:n],
                                                       spec.image_size)))
    grids = tuple((h + 1, w) for h, w in spec.grids)
    out.append(("tokens on another grid", VFMSpec(spec.num_layers, spec.token_dims, grids, spec.strides,
                                                  spec.image_size)))
    return out


def check_adapter(factory: Callable[[VFMSpec, int], Adapter], spec: VFMSpec | None = None,
                  out_dim: int = 16) -> FeaturePyramid:
    """Verify the adapter contract (see :class:`vg3s.interfaces.Adapter`); returns one output pyramid.

    A failed check raises :class:`ConformanceError` (an ``AssertionError``) naming the check, what was fed,
    what was expected and what came back; an exception of the plugin is reported as the failure of the check
    that called it.
    """
    torch.manual_seed(0)
    spec = spec or small_spec()
    built = f"factory({tokens_text(spec, 'a spec for ')}, out_dim={out_dim})"
    adapter = Checker("the adapter factory").step("build", built, "a vg3s.interfaces.Adapter",
                                                   lambda: factory(spec, out_dim))
    name = type(adapter).__name__
    c = Checker(name)
    c.expect(isinstance(adapter, Adapter), "is an Adapter", built, "an instance of vg3s.interfaces.Adapter",
             f"a {type(adapter).__name__}")
    tokens = random_tokens(spec)
    b, s = tokens.layers[0].shape[:2]
    fed = f"random {tokens_text(spec)}, batch {b}, {s} cameras"

    declared = c.step("declares its pyramid", "nothing (the `pyramid` property)", "a vg3s.interfaces.PyramidSpec",
                      lambda: adapter.pyramid)
    c.expect(isinstance(declared, PyramidSpec), "declares its pyramid", "nothing (the `pyramid` property)",
             "a vg3s.interfaces.PyramidSpec", describe(declared))
    want = (f"a FeaturePyramid of {declared.num_levels} levels [{b}, {s}, {out_dim}, h, w], strides "
            f"{declared.strides} (the declared pyramid)")
    adapter.train()
    out = c.step("forward in train mode", fed, want, lambda: adapter(tokens))
    c.expect(isinstance(out, FeaturePyramid), "forward returns a FeaturePyramid", fed,
             "a vg3s.interfaces.FeaturePyramid", lambda: describe(out))
    c.expect(len(out.levels) >= 1, "at least one level", fed, want, "no levels")
    c.step("returns the declared pyramid", fed, want, lambda: declared.check(out))
    for k, x in enumerate(out.levels):
        c.expect(tuple(x.shape[:3]) == (b, s, out_dim), "levels are [B, S, out_dim, h, w]", fed,
                 f"level {k} [{b}, {s}, {out_dim}, h, w]", f"level {k} {list(x.shape)}")
        c.expect(bool(torch.isfinite(x).all()), "levels are finite", fed, f"level {k} without NaN/inf",
                 lambda x=x, k=k: f"level {k} with {int((~torch.isfinite(x)).sum())} NaN/inf values")
    c.step("backward", f"the square mean of the levels of {fed}", "gradients in every parameter",
           lambda: sum(x.float().square().mean() for x in out.levels).backward())
    no_grad = [n for n, p in adapter.named_parameters() if p.requires_grad and (p.grad is None or
                                                                               not torch.isfinite(p.grad).all())]
    c.expect(not no_grad, "every parameter gets a finite gradient", f"backward of the levels of {fed}",
             "a finite gradient in every trainable parameter", lambda: f"none or NaN/inf in {no_grad[:8]}")

    adapter.eval()
    with torch.no_grad():
        ref = c.step("forward in eval mode", fed, want, lambda: adapter(tokens)).levels
        again = c.step("deterministic in eval mode", f"the same {fed} twice", "the same levels",
                       lambda: adapter(tokens)).levels
        c.same(ref, again, "deterministic in eval mode", f"the same {fed} twice")

        def round_trip() -> list[torch.Tensor]:
            twin = factory(spec, out_dim)
            twin.load_state_dict(adapter.state_dict(), strict=True)
            return twin.eval()(tokens).levels

        rt = "factory() again, load_state_dict(adapter.state_dict(), strict=True), the same tokens"
        c.same(ref, c.step("state-dict round trip", rt, "the same levels", round_trip), "state-dict round trip", rt)

        for what, wrong in _wrong_specs(spec):
            c.raises_contract(f"rejects {what}", f"{tokens_text(wrong)} to an adapter built for {tokens_text(spec)}",
                              lambda wrong=wrong: adapter(random_tokens(wrong)))
    return out
