"""The VFM conformance check: :func:`check_vfm` and the random images it feeds."""

from __future__ import annotations

from collections.abc import Callable

import torch

from vg3s.interfaces import VFM, VFMSpec, VFMTokens

from .report import Checker, describe, shape, tokens_text

__all__ = ["check_vfm", "random_images"]


def random_images(vfm: VFM, image_size: tuple[int, int] | None = None, batch: int = 1, frames: int = 1,
                  cameras: int = 2, seed: int = 0) -> torch.Tensor:
    """Images ``[B, T, S, 3, H, W]`` in [0, 1]; default size is 2 x 4 patches (x 2 per 14-/16-px patch)."""
    p = vfm.patch_size
    h, w = image_size or (p * max(2, 28 // p), p * max(4, 56 // p))
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, frames, cameras, 3, h, w, generator=g)


def _images(x: torch.Tensor) -> str:
    return f"images {shape(x)} (B, T, S, 3, H, W) in [0, 1]"


def check_vfm(factory: Callable[[], VFM], image_size: tuple[int, int] | None = None, frames: int = 1,
              cameras: int = 2) -> VFMTokens:
    """Verify the VFM contract (see :class:`vg3s.interfaces.VFM`); returns the tokens of one forward.

    A failed check raises :class:`ConformanceError` (an ``AssertionError``) naming the check, what was fed,
    what was expected and what came back; an exception of the plugin is reported as the failure of the check
    that called it.
    """
    torch.manual_seed(0)
    c = Checker("the VFM factory")
    vfm = c.step("build", "factory()", "a vg3s.interfaces.VFM", factory)
    name = type(vfm).__name__
    c = Checker(name)
    c.expect(isinstance(vfm, VFM), "is a VFM", "factory()", "an instance of vg3s.interfaces.VFM",
             f"a {type(vfm).__name__} ({type(vfm).__mro__[1:3]})")
    c.expect(isinstance(getattr(vfm, "num_layers", None), int) and vfm.num_layers > 0, "declares num_layers",
             "nothing (an attribute)", "num_layers: a positive int", lambda: repr(getattr(vfm, "num_layers", None)))
    c.expect(len(getattr(vfm, "token_dims", ())) == vfm.num_layers, "declares token_dims", "nothing (an attribute)",
             f"token_dims with num_layers={vfm.num_layers} entries", lambda: repr(getattr(vfm, "token_dims", None)))
    images = c.step("random images", f"image_size={image_size}", "images of a patch-multiple size",
                    lambda: random_images(vfm, image_size, batch=2, frames=frames, cameras=cameras))
    b, _, s, _, h, w = images.shape
    fed = _images(images)
    spec = c.step("spec", f"spec(({h}, {w}))", "a vg3s.interfaces.VFMSpec", lambda: vfm.spec((h, w)))
    c.expect(isinstance(spec, VFMSpec), "spec", f"spec(({h}, {w}))", "a vg3s.interfaces.VFMSpec", describe(spec))

    vfm.eval()
    want = f"VFMTokens laid out as spec(({h}, {w})): {tokens_text(spec)}"
    tokens = c.step("forward in eval mode", fed, want, lambda: vfm(images))
    c.expect(isinstance(tokens, VFMTokens), "forward returns VFMTokens", fed, "a vg3s.interfaces.VFMTokens",
             lambda: describe(tokens))
    c.expect(len(tokens.layers) == vfm.num_layers, "one token layer per num_layers", fed,
             f"{vfm.num_layers} layers (num_layers)", f"{len(tokens.layers)} layers")
    c.expect(tokens.spec == spec, "tokens match spec()", fed, want, lambda: tokens_text(tokens.spec) +
             f", strides {tuple(tokens.spec.strides)}, image size {tokens.spec.image_size}")
    for j, x in enumerate(tokens.layers):
        c.expect(x.dtype == torch.float32, "tokens are float32", fed, f"layer {j} float32", f"layer {j} {x.dtype}")
        c.expect(tuple(x.shape[:2]) == (b, s), "tokens keep batch and cameras", fed,
                 f"layer {j} [{b}, {s}, L, D]", f"layer {j} {list(x.shape)}")
        c.expect(bool(torch.isfinite(x).all()), "tokens are finite", fed, f"layer {j} without NaN/inf",
                 lambda x=x, j=j: f"layer {j} with {int((~torch.isfinite(x)).sum())} NaN/inf values")
    again = c.step("deterministic in eval mode", f"the same {fed} twice", "the same tokens", lambda: vfm(images))
    c.same(tokens.layers, again.layers, "deterministic in eval mode", f"the same {fed} twice")

    tokens = _check_train_mode(c, vfm, images, fed, want, tokens)

    def round_trip() -> list[torch.Tensor]:
        twin = factory()
        twin.load_state_dict(vfm.state_dict(), strict=True)
        return twin.eval()(images).layers

    rt = "factory() again, load_state_dict(vfm.state_dict(), strict=True), the same images"
    c.same(tokens.layers, c.step("state-dict round trip", rt, "the same tokens", round_trip), "state-dict round trip",
           rt)

    c.raises_contract("rejects a 5-D image tensor", _images(images[:, 0]).replace("(B, T, S, 3, H, W)", "(no T)"),
                      lambda: vfm(images[:, 0]))
    if vfm.patch_size > 1:
        c.raises_contract(f"rejects an image height that is not a multiple of patch_size={vfm.patch_size}",
                          _images(images[..., : h - 1, :]), lambda: vfm(images[..., : h - 1, :]))
    return tokens


def _check_train_mode(c: Checker, vfm: VFM, images: torch.Tensor, fed: str, want: str,
                      tokens: VFMTokens) -> VFMTokens:
    """The frozen contract (no trainable parameters, eval mode, no graph), or a trainable VFM's backward; returns
    the eval-mode tokens to compare the round trip with (a trainable VFM's BatchNorm statistics move)."""
    if vfm.frozen:
        trainable = [n for n, p in vfm.named_parameters() if p.requires_grad]
        c.expect(not trainable, "frozen: no trainable parameters", "frozen=True", "requires_grad=False everywhere",
                 lambda: f"trainable parameters {trainable[:5]}")
        vfm.train()
        c.expect(not vfm.training, "frozen: stays in eval mode", ".train()", "vfm.training == False", "True")

        def grad_forward() -> VFMTokens:
            with torch.enable_grad():
                return vfm(images)

        out = c.step("frozen: no autograd graph", f"{fed} under torch.enable_grad()", "tokens without grad",
                     grad_forward)
        c.expect(not any(x.requires_grad for x in out.layers), "frozen: no autograd graph",
                 f"{fed} under torch.enable_grad()", "tokens with requires_grad=False", "tokens that require grad")
    else:
        vfm.train()

        def backward() -> None:
            with torch.enable_grad():
                out = vfm(images)
            sum(x.float().mean() for x in out.layers).backward()

        c.step("trainable: backward", f"{fed} in train mode, then backward of the mean tokens",
               "gradients in the parameters", backward)
        c.expect(any(p.grad is not None for p in vfm.parameters()), "trainable: gradients reach the parameters",
                 f"{fed} in train mode, then backward", "a gradient in some parameter", "no parameter got one")
        vfm.zero_grad(set_to_none=True)
        vfm.eval()
        tokens = c.step("forward in eval mode", fed, want, lambda: vfm(images))  # BatchNorm statistics moved
    return tokens
