"""Conformance kit for plugin authors.

Run these from your plugin's tests (vg3s's own suite runs them over every discovered plugin)::

    from vg3s.testing import check_adapter, check_dataset, check_vfm, plugin_config

    def test_my_vfm():
        check_vfm(lambda: MyVFM(variant="tiny"))

    def test_my_adapter():
        check_adapter(lambda spec, dim: MyAdapter(spec, dim), spec=small_spec())

    def test_my_dataset(tmp_path):
        check_dataset(MyDataConfig.conformance_config(tmp_path))

Each check builds the module twice through the factory (for the state-dict round trip), runs a
tiny forward on random input and raises :class:`ConformanceError` (an ``AssertionError``) naming the check that
failed, what it fed the plugin, what it expected and what came back; an exception the plugin raises is reported
the same way, as the failure of the check that called it (the plugin's traceback chained below).
"""

from __future__ import annotations

import copy
import dataclasses
import os
import tempfile
from collections.abc import Callable
from typing import Any

import torch

from vg3s.interfaces import VFM, Adapter, ContractError, FeaturePyramid, PyramidSpec, VFMSpec, VFMTokens

__all__ = ["check_vfm", "check_adapter", "check_dataset", "plugin_config", "small_spec", "random_tokens",
           "random_images", "ConformanceError"]


def plugin_config(group: str, name: str, preset: str = "demo", **overrides: Any) -> dict[str, Any]:
    """The plugin's config as a plain dict: dataclass defaults, then ``presets[preset]``, then ``overrides``."""
    from vg3s.registry import load_config_class

    cls = load_config_class(group, name)
    cfg = {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)}
    cfg.update(copy.deepcopy(getattr(cls, "presets", {}).get(preset, {})))
    cfg.update(overrides)
    return cfg


def random_images(vfm: VFM, image_size: tuple[int, int] | None = None, batch: int = 1, frames: int = 1,
                  cameras: int = 2, seed: int = 0) -> torch.Tensor:
    """Images ``[B, T, S, 3, H, W]`` in [0, 1]; default size is 2 x 4 patches (x 2 per 14-/16-px patch)."""
    p = vfm.patch_size
    h, w = image_size or (p * max(2, 28 // p), p * max(4, 56 // p))
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, frames, cameras, 3, h, w, generator=g)


class ConformanceError(AssertionError):
    """A failed check of the kit: names the check, what it fed the plugin, what it expected and what came back.

    Attributes:
        subject: the plugin class under test (``ExamplePyramid``).
        check: the name of the check (``"rejects tokens of the wrong width"``).
        fed, expected, got: what the check gave the plugin, what it wanted back and what it got.
    """

    def __init__(self, subject: str, check: str, fed: str, expected: str, got: str) -> None:
        self.subject, self.check, self.fed, self.expected, self.got = subject, check, fed, expected, got
        super().__init__(f"{subject}: conformance check '{check}' failed\n"
                         f"  fed:      {fed}\n  expected: {expected}\n  got:      {got}")


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


class _Checker:
    """The checks of one plugin: :meth:`step` wraps a plugin call (its exception becomes a
    :class:`ConformanceError` of that check), :meth:`expect` states a rule about what came back."""

    def __init__(self, subject: str) -> None:
        self.subject = subject

    def fail(self, check: str, fed: str, expected: str, got: str) -> None:
        raise ConformanceError(self.subject, check, fed, expected, got)

    def expect(self, cond: bool, check: str, fed: str, expected: str, got: Any) -> None:
        if not cond:
            self.fail(check, fed, expected, str(got() if callable(got) else got))

    def step(self, check: str, fed: str, expected: str, fn: Callable[[], Any]) -> Any:
        """``fn()``; a plugin exception is reported as the failure of ``check`` (its traceback chained)."""
        try:
            return fn()
        except ConformanceError:
            raise
        except Exception as e:  # noqa: BLE001 - any plugin exception is this check's failure
            raise ConformanceError(self.subject, check, fed, expected, f"it raised {_first_line(e)}") from e

    def raises_contract(self, check: str, fed: str, fn: Callable[[], Any]) -> None:
        """``fn()`` must raise :class:`~vg3s.errors.ContractError` (another exception or none fails ``check``)."""
        expected = "a vg3s.errors.ContractError naming the problem"
        try:
            out = fn()
        except ContractError:
            return
        except Exception as e:  # noqa: BLE001 - the wrong exception is this check's failure
            raise ConformanceError(self.subject, check, fed, expected,
                                   f"it raised {_first_line(e)} instead (check the input before using it, or "
                                   "let the vg3s base class check it)") from e
        self.fail(check, fed, expected, f"no error; it returned {_describe(out)}")

    def same(self, a: list[torch.Tensor], b: list[torch.Tensor], check: str, fed: str, atol: float = 1e-5) -> None:
        self.expect(len(a) == len(b), check, fed, f"{len(a)} outputs", f"{len(b)} outputs")
        for j, (x, y) in enumerate(zip(a, b)):
            self.expect(x.shape == y.shape and torch.allclose(x, y, atol=atol, rtol=1e-4), check, fed,
                        f"output {j} equal to the reference (atol {atol:g}, rtol 1e-4)",
                        lambda x=x, y=y, j=j: f"output {j} differs: max abs diff {(x - y).abs().max().item():.3g}"
                        if x.shape == y.shape else f"output {j} of shape {tuple(y.shape)}, not {tuple(x.shape)}")


def _shape(x: Any) -> str:
    return f"[{', '.join(map(str, x.shape))}] {str(x.dtype).removeprefix('torch.')}" if isinstance(x, torch.Tensor) \
        else type(x).__name__


def _describe(out: Any) -> str:
    """A short account of a plugin's return value (shapes, not values)."""
    if isinstance(out, VFMTokens):
        return (f"VFMTokens with {len(out.layers)} layers {[_shape(x) for x in out.layers][:4]}"
                f"{' ...' if len(out.layers) > 4 else ''}, grids {out.grids[:4]}")
    if isinstance(out, FeaturePyramid):
        return f"FeaturePyramid with levels {[_shape(x) for x in out.levels]}, strides {out.strides}"
    if isinstance(out, torch.Tensor):
        return f"a tensor {_shape(out)}"
    return f"a {type(out).__name__}"


def _images(x: torch.Tensor) -> str:
    return f"images {_shape(x)} (B, T, S, 3, H, W) in [0, 1]"


def _tokens(spec: VFMSpec, what: str = "") -> str:
    return (f"{what}tokens of {spec.num_layers} layers, dims {tuple(spec.token_dims)}, grids "
            f"{tuple(tuple(g) for g in spec.grids)}")


def check_vfm(factory: Callable[[], VFM], image_size: tuple[int, int] | None = None, frames: int = 1,
              cameras: int = 2) -> VFMTokens:
    """Verify the VFM contract (see :class:`vg3s.interfaces.VFM`); returns the tokens of one forward.

    A failed check raises :class:`ConformanceError` (an ``AssertionError``) naming the check, what was fed,
    what was expected and what came back; an exception of the plugin is reported as the failure of the check
    that called it.
    """
    torch.manual_seed(0)
    c = _Checker("the VFM factory")
    vfm = c.step("build", "factory()", "a vg3s.interfaces.VFM", factory)
    name = type(vfm).__name__
    c = _Checker(name)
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
    c.expect(isinstance(spec, VFMSpec), "spec", f"spec(({h}, {w}))", "a vg3s.interfaces.VFMSpec", _describe(spec))

    vfm.eval()
    want = f"VFMTokens laid out as spec(({h}, {w})): {_tokens(spec)}"
    tokens = c.step("forward in eval mode", fed, want, lambda: vfm(images))
    c.expect(isinstance(tokens, VFMTokens), "forward returns VFMTokens", fed, "a vg3s.interfaces.VFMTokens",
             lambda: _describe(tokens))
    c.expect(len(tokens.layers) == vfm.num_layers, "one token layer per num_layers", fed,
             f"{vfm.num_layers} layers (num_layers)", f"{len(tokens.layers)} layers")
    c.expect(tokens.spec == spec, "tokens match spec()", fed, want, lambda: _tokens(tokens.spec) +
             f", strides {tuple(tokens.spec.strides)}, image size {tokens.spec.image_size}")
    for j, x in enumerate(tokens.layers):
        c.expect(x.dtype == torch.float32, "tokens are float32", fed, f"layer {j} float32", f"layer {j} {x.dtype}")
        c.expect(tuple(x.shape[:2]) == (b, s), "tokens keep batch and cameras", fed,
                 f"layer {j} [{b}, {s}, L, D]", f"layer {j} {list(x.shape)}")
        c.expect(bool(torch.isfinite(x).all()), "tokens are finite", fed, f"layer {j} without NaN/inf",
                 lambda x=x, j=j: f"layer {j} with {int((~torch.isfinite(x)).sum())} NaN/inf values")
    again = c.step("deterministic in eval mode", f"the same {fed} twice", "the same tokens", lambda: vfm(images))
    c.same(tokens.layers, again.layers, "deterministic in eval mode", f"the same {fed} twice")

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
    built = f"factory({_tokens(spec, 'a spec for ')}, out_dim={out_dim})"
    adapter = _Checker("the adapter factory").step("build", built, "a vg3s.interfaces.Adapter",
                                                   lambda: factory(spec, out_dim))
    name = type(adapter).__name__
    c = _Checker(name)
    c.expect(isinstance(adapter, Adapter), "is an Adapter", built, "an instance of vg3s.interfaces.Adapter",
             f"a {type(adapter).__name__}")
    tokens = random_tokens(spec)
    b, s = tokens.layers[0].shape[:2]
    fed = f"random {_tokens(spec)}, batch {b}, {s} cameras"

    declared = c.step("declares its pyramid", "nothing (the `pyramid` property)", "a vg3s.interfaces.PyramidSpec",
                      lambda: adapter.pyramid)
    c.expect(isinstance(declared, PyramidSpec), "declares its pyramid", "nothing (the `pyramid` property)",
             "a vg3s.interfaces.PyramidSpec", _describe(declared))
    want = (f"a FeaturePyramid of {declared.num_levels} levels [{b}, {s}, {out_dim}, h, w], strides "
            f"{declared.strides} (the declared pyramid)")
    adapter.train()
    out = c.step("forward in train mode", fed, want, lambda: adapter(tokens))
    c.expect(isinstance(out, FeaturePyramid), "forward returns a FeaturePyramid", fed,
             "a vg3s.interfaces.FeaturePyramid", lambda: _describe(out))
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
            c.raises_contract(f"rejects {what}", f"{_tokens(wrong)} to an adapter built for {_tokens(spec)}",
                              lambda wrong=wrong: adapter(random_tokens(wrong)))
    return out


def check_dataset(cfg: Any, bad_root: bool = True) -> Any:
    """Verify a dataset plugin's config (a :class:`~vg3s.data.configs.DataConfig` on a small dataset, e.g. its
    ``conformance_config(tmp_dir)``); returns the collated :class:`~vg3s.interfaces.MultiViewBatch` of two samples.

    Checks: the label spec is a consistent :class:`~vg3s.data.labels.LabelSpec`; the builder returns ``(train,
    val)`` datasets that carry that spec, ``num_frames`` and ``set_epoch``; one item of each follows
    :mod:`vg3s.data.dataset` (``images [T, S, 3, H, W]`` float32 in [0, 1] with ``S`` the spec's cameras and
    ``(H, W) = data.image_size``, finite ``lidar2img [T, S, 4, 4]``, labels on the grid within the spec's ids,
    a bool ``mask`` of the grid's shape if any, a ``meta`` dict with a ``token``); ``label_grid`` (if defined)
    equals the item's labels with the mask applied; items collate into a ``MultiViewBatch``; with ``bad_root``,
    a root that does not exist raises :class:`~vg3s.errors.DataError` naming it (unless the dataset generates a
    missing root: ``generates_missing_root``, the synthetic data).
    """
    from vg3s.data import collate_batch
    from vg3s.data.builder import build_datasets, voxel_grid
    from vg3s.data.configs import DataConfig
    from vg3s.data.labels import IGNORE_INDEX, LabelSpec
    from vg3s.errors import DataError

    if not isinstance(cfg, DataConfig):
        raise ConformanceError("check_dataset", "is a DataConfig", f"a {type(cfg).__name__}",
                               "a vg3s.data.configs.DataConfig (e.g. MyDataConfig.conformance_config(tmp_path))",
                               f"a {type(cfg).__name__}")
    name = type(cfg).__name__
    c = _Checker(name)
    cfg = c.step("config check", f"{name}.check('data')", "a valid config", lambda: cfg.check("data"))
    labels = c.step("label spec", f"{name}.label_spec()", "a vg3s.data.labels.LabelSpec", cfg.label_spec)
    c.expect(isinstance(labels, LabelSpec), "label spec", f"{name}.label_spec()", "a vg3s.data.labels.LabelSpec",
             f"a {type(labels).__name__}")
    c.expect(not labels.problems(), "label spec is consistent", f"{name}.label_spec()", "no problems",
             lambda: "; ".join(labels.problems()))
    c.expect(len(labels.camera_names) >= 1, "label spec names cameras", f"{name}.label_spec()",
             "at least one camera name", "no camera names")
    c.expect(cfg.image_size is not None, "conformance config sets image_size", f"{name} as given",
             "data.image_size set: give the conformance config a data.image_size (the size the items must have)",
             "image_size=None")
    grid = c.step("voxel grid", f"grid {cfg.grid}", "a valid vg3s.interfaces.VoxelGrid", lambda: voxel_grid(cfg))
    h, w = (int(v) for v in cfg.image_size)
    built = f"build_datasets({name}, image_size=({h}, {w}), seed=0)"
    splits = c.step("builds (train, val)", built, "a (train, val) pair of datasets",
                    lambda: build_datasets(cfg, (h, w), seed=0))
    c.expect(isinstance(splits, (tuple, list)) and len(splits) == 2, "builds (train, val)", built,
             "a (train, val) pair of datasets", lambda: _describe(splits))
    train, val = splits
    items = []
    for split, ds in (("train", train), ("val", val)):
        where = f"the {split} split of {built}"
        size = c.step(f"{split} split has a length", f"len() of {where}", "an int >= 1", lambda ds=ds: len(ds))
        c.expect(size >= 1, f"{split} split is not empty", f"len() of {where}", "at least 1 item", f"{size} items")
        c.expect(getattr(ds, "labels", None) == labels, f"{split} split carries the label spec", where,
                 f"dataset.labels must be the config's label spec, {name}.label_spec() ({labels.name})",
                 lambda ds=ds: f"dataset.labels = {getattr(getattr(ds, 'labels', None), 'name', None)!r}")
        c.expect(getattr(ds, "num_frames", None) == cfg.num_frames, f"{split} split carries num_frames", where,
                 f"dataset.num_frames == data.num_frames ({cfg.num_frames})",
                 lambda ds=ds: f"dataset.num_frames = {getattr(ds, 'num_frames', None)!r}")
        c.expect(callable(getattr(ds, "set_epoch", None)), f"{split} split has set_epoch", where,
                 "a method set_epoch(epoch)", "no set_epoch")
        item = c.step(f"{split} item 0", f"{where}[0]", "a dict with images, lidar2img, occupancy, meta",
                      lambda ds=ds: ds[0])
        c.expect(isinstance(item, dict) and all(k in item for k in ("images", "lidar2img", "occupancy")),
                 f"{split} item 0 is a dict", f"{where}[0]", "a dict with images, lidar2img, occupancy, meta",
                 lambda item=item: f"keys {sorted(item)}" if isinstance(item, dict) else _describe(item))
        fed = f"{where}[0]"
        t, s = cfg.num_frames, len(labels.camera_names)
        img = item["images"]
        c.expect(isinstance(img, torch.Tensor) and tuple(img.shape) == (t, s, 3, h, w) and img.dtype == torch.float32,
                 "images shape and dtype", fed, f"images [{t}, {s}, 3, {h}, {w}] float32 (T, S, 3, H, W)",
                 lambda img=img: f"images {_shape(img)}")
        c.expect(float(img.min()) >= 0.0 and float(img.max()) <= 1.0, "images in [0, 1]", fed, "values in [0, 1]",
                 lambda img=img: f"values in [{float(img.min()):.3g}, {float(img.max()):.3g}]")
        l2i = item["lidar2img"]
        c.expect(isinstance(l2i, torch.Tensor) and tuple(l2i.shape) == (t, s, 4, 4) and bool(torch.isfinite(l2i).all()),
                 "lidar2img shape, finite", fed, f"finite lidar2img [{t}, {s}, 4, 4]",
                 lambda l2i=l2i: f"lidar2img {_shape(l2i)}" + ("" if not isinstance(l2i, torch.Tensor) or
                                                               bool(torch.isfinite(l2i).all()) else " with NaN/inf"))
        occ = torch.as_tensor(item["occupancy"]).long()
        c.expect(tuple(occ.shape) == grid.shape, "occupancy on the grid", fed, f"occupancy {list(grid.shape)}",
                 f"occupancy {list(occ.shape)}")
        valid = (occ >= 0) & ((occ < labels.num_labels) | (occ == labels.ignore_label) | (occ == IGNORE_INDEX))
        c.expect(bool(valid.all()), "occupancy ids in the label spec", fed,
                 f"ids 0..{labels.num_labels - 1}, {labels.ignore_label} or {IGNORE_INDEX}",
                 lambda occ=occ, valid=valid: f"ids {occ[~valid].unique()[:5].tolist()}")
        mask = item.get("mask")
        if mask is not None:
            c.expect(isinstance(mask, torch.Tensor) and tuple(mask.shape) == grid.shape and mask.dtype == torch.bool,
                     "mask on the grid", fed, f"a bool mask {list(grid.shape)}",
                     lambda mask=mask: f"mask {_shape(mask)}")
        meta = item.get("meta")
        c.expect(isinstance(meta, dict) and "token" in meta, "meta has a token", fed, "meta: a dict with a 'token'",
                 lambda meta=meta: f"meta keys {sorted(meta)}" if isinstance(meta, dict) else f"meta {_describe(meta)}")
        if callable(getattr(ds, "label_grid", None)):
            scored = occ if mask is None else occ.masked_fill(~mask, IGNORE_INDEX)
            lg = c.step(f"{split} label_grid(0)", f"{where}.label_grid(0)", "item 0's labels (mask applied)",
                        lambda ds=ds: ds.label_grid(0))
            c.expect(torch.equal(torch.as_tensor(lg).long(), scored), "label_grid equals the item's labels",
                     f"{where}.label_grid(0)", "item 0's occupancy with the mask applied",
                     lambda lg=lg, scored=scored: f"{int((torch.as_tensor(lg).long() != scored).sum())} voxels differ"
                     if torch.as_tensor(lg).shape == scored.shape else f"shape {list(torch.as_tensor(lg).shape)}")
        items.append(item)
    batch = c.step("items collate into a MultiViewBatch", "train item 0 and val item 0 to vg3s.data.collate_batch",
                   "a vg3s.interfaces.MultiViewBatch", lambda: collate_batch(items))
    if bad_root and not cfg.generates_missing_root:
        with tempfile.TemporaryDirectory() as tmp:
            where = os.path.join(tmp, "missing-root")
            fed = f"build_datasets({name} with root={where!r}) (a root that does not exist)"
            expected = "a vg3s.errors.DataError naming the root"
            try:
                build_datasets(dataclasses.replace(cfg, root=where), (h, w))
            except DataError as e:
                c.expect(where in str(e), "a missing root is a DataError naming it", fed, expected,
                         f"DataError without the root: {e}")
            except Exception as e:  # noqa: BLE001 - the wrong exception is this check's failure
                raise ConformanceError(name, "a missing root is a DataError naming it", fed, expected,
                                       f"it raised {_first_line(e)}") from e
            else:
                c.fail("a missing root is a DataError naming it", fed, expected, "no error")
    return batch
