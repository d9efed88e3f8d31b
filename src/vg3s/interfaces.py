"""Public contracts between the pieces of a vg3s pipeline.

Every plugin talks to the rest of vg3s through the types in this module and
nothing else, so a third-party VFM or adapter only needs to honour them:

    images [B, T, S, 3, H, W] --VFM--> VFMTokens --adapter--> FeaturePyramid
        --decoder--> GaussianSet --splatting--> occupancy [B, X, Y, Z, K]

Shape letters used throughout the package:

* ``B`` batch, ``T`` frames (the last one is the current frame), ``S`` cameras;
* ``N`` VFM layers, ``L_j = h_j * w_j`` patch tokens of layer ``j``, ``D_j`` its width;
* ``K`` pyramid levels, ``D`` the decoder width, ``J`` Gaussians, ``C`` semantic logits.

Labels are the dataset's (:class:`vg3s.data.labels.LabelSpec`): ``K`` label ids, empty last, 255 = ignored.

This module imports only ``torch`` (and the torch-free :mod:`vg3s.system` and :mod:`vg3s.data.labels`) so that
plugin packages can depend on it cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor, nn

from vg3s.data.labels import IGNORE_INDEX
from vg3s.errors import ContractError
from vg3s.system.precision import PRECISIONS, resolve_compute_dtype

__all__ = [
    "MultiViewBatch",
    "VFMSpec",
    "VFMTokens",
    "FeaturePyramid",
    "PyramidSpec",
    "GaussianSet",
    "VFM",
    "Adapter",
    "ContractError",
    "VoxelGrid",
]

def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ContractError(msg)


# --------------------------------------------------------------------------- grid
@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel grid in the LiDAR frame with cubic voxels.

    Attributes:
        pc_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` metres; the paper uses
            ``(-50, -50, -5, 50, 50, 3)``.
        voxel_size: edge length in metres (paper: 0.5, giving 200 x 200 x 16).
    """

    pc_range: tuple[float, float, float, float, float, float] = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    voxel_size: float = 0.5

    def __post_init__(self) -> None:
        r, v = self.pc_range, self.voxel_size
        _check(len(r) == 6 and v > 0, f"VoxelGrid needs 6 range values and voxel_size > 0, got {r}, {v}")
        for a in range(3):
            n = (r[a + 3] - r[a]) / v
            _check(n > 0 and abs(n - round(n)) < 1e-6,
                   f"VoxelGrid: extent {r[a + 3] - r[a]} m along axis {'xyz'[a]} is not a whole number of "
                   f"{v} m voxels; change data.grid.pc_range or data.grid.voxel_size")

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(X, Y, Z)`` voxel counts."""
        r, v = self.pc_range, self.voxel_size
        return tuple(int(round((r[a + 3] - r[a]) / v)) for a in range(3))  # type: ignore[return-value]

    @property
    def lower(self) -> tuple[float, float, float]:
        return tuple(self.pc_range[:3])  # type: ignore[return-value]

    def centers(self, device: torch.device | str | None = None) -> Tensor:
        """Voxel centres ``[X, Y, Z, 3]`` in metres: ``(i + 0.5) * voxel_size + lower``."""
        axes = [torch.arange(n, device=device, dtype=torch.float32) for n in self.shape]
        idx = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
        return (idx + 0.5) * self.voxel_size + torch.tensor(self.lower, device=device)

    def index_of(self, points: Tensor) -> Tensor:
        """Integer voxel indices ``floor((p - lower) / voxel_size)`` of points ``[..., 3]`` (unclamped)."""
        lower = torch.tensor(self.lower, device=points.device, dtype=points.dtype)
        return torch.floor((points - lower) / self.voxel_size).long()


# --------------------------------------------------------------------------- data
@dataclass
class MultiViewBatch:
    """A batch of surround-view samples.

    Attributes:
        images: ``[B, T, S, 3, H, W]`` float in [0, 1]; frame ``T - 1`` is the current one,
            cameras in nuScenes order (FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT).
        lidar2img: ``[B, T, S, 4, 4]`` projection from the current LiDAR frame to pixels of
            each image (after any resize / crop), ``[u*d, v*d, d, 1] = lidar2img @ [x, y, z, 1]``.
        occupancy: ``[B, X, Y, Z]`` int64 labels (the dataset's :class:`~vg3s.data.labels.LabelSpec` ids) or ``None``.
        mask: ``[B, X, Y, Z]`` bool, the voxels that count in losses and metrics (Occ3D's camera mask), or ``None``
            for all of them.
        meta: one dict per sample (token, scene, file names, ...).
    """

    images: Tensor
    lidar2img: Tensor
    occupancy: Tensor | None = None
    meta: list[dict[str, Any]] = field(default_factory=list)
    mask: Tensor | None = None

    def __post_init__(self) -> None:
        _check(self.images.dim() == 6 and self.images.shape[3] == 3,
               f"MultiViewBatch.images must be [B, T, S, 3, H, W], got {tuple(self.images.shape)}")
        b, t, s = self.images.shape[:3]
        _check(tuple(self.lidar2img.shape) == (b, t, s, 4, 4),
               f"MultiViewBatch.lidar2img must be [{b}, {t}, {s}, 4, 4], got {tuple(self.lidar2img.shape)}")
        _check(self.images.is_floating_point(),
               f"MultiViewBatch.images must be float in [0, 1], got {self.images.dtype}")
        if self.occupancy is not None:
            _check(self.occupancy.dim() == 4 and self.occupancy.shape[0] == b,
                   f"MultiViewBatch.occupancy must be [{b}, X, Y, Z], got {tuple(self.occupancy.shape)}")
            _check(not self.occupancy.is_floating_point(),
                   f"MultiViewBatch.occupancy must hold integer labels, got {self.occupancy.dtype}")
        _check(not self.meta or len(self.meta) == b,
               f"MultiViewBatch.meta has {len(self.meta)} entries for {b} samples")
        if self.mask is not None:
            _check(self.occupancy is not None and self.mask.shape == self.occupancy.shape
                   and self.mask.dtype == torch.bool,
                   f"MultiViewBatch.mask must be a bool tensor shaped like occupancy, got {tuple(self.mask.shape)} "
                   f"{self.mask.dtype}")

    def scored_occupancy(self) -> Tensor | None:
        """``occupancy`` with the voxels outside ``mask`` set to 255 (ignored by losses and metrics)."""
        if self.occupancy is None or self.mask is None:
            return self.occupancy
        return self.occupancy.masked_fill(~self.mask, IGNORE_INDEX)

    @property
    def batch_size(self) -> int:
        return self.images.shape[0]

    @property
    def image_size(self) -> tuple[int, int]:
        """``(H, W)`` of the images."""
        return tuple(self.images.shape[-2:])  # type: ignore[return-value]

    def pin_memory(self) -> MultiViewBatch:
        """The batch in page-locked host memory (``DataLoader(pin_memory=True)`` calls this for custom types)."""
        occ, mask = (None if t is None else t.pin_memory() for t in (self.occupancy, self.mask))
        return replace(self, images=self.images.pin_memory(), lidar2img=self.lidar2img.pin_memory(), occupancy=occ,
                       mask=mask)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> MultiViewBatch:
        occ, mask = (None if t is None else t.to(device, non_blocking=non_blocking)
                     for t in (self.occupancy, self.mask))
        return replace(self, images=self.images.to(device, non_blocking=non_blocking),
                       lidar2img=self.lidar2img.to(device, non_blocking=non_blocking), occupancy=occ, mask=mask)


# --------------------------------------------------------------------------- VFM
@dataclass(frozen=True)
class VFMSpec:
    """What an adapter needs to know about a VFM at a given input size.

    Attributes:
        num_layers: ``N``, the number of token layers the VFM returns.
        token_dims: ``(D_1, ..., D_N)``.
        grids: ``((h_1, w_1), ..., (h_N, w_N))`` patch grids, ``L_j = h_j * w_j``.
        strides: input pixels per token along each axis, one per layer.
        image_size: ``(H, W)`` the spec was computed for.
    """

    num_layers: int
    token_dims: tuple[int, ...]
    grids: tuple[tuple[int, int], ...]
    strides: tuple[int, ...]
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        n = self.num_layers
        _check(len(self.token_dims) == n and len(self.grids) == n and len(self.strides) == n,
               f"VFMSpec lists must all have num_layers={n} entries")


@dataclass
class VFMTokens:
    """Per-layer patch tokens of the current frame.

    Attributes:
        layers: ``N`` tensors ``[B, S, L_j, D_j]``, camera / register tokens removed.
        grids: ``(h_j, w_j)`` per layer with ``L_j = h_j * w_j`` (row-major).
        strides: input pixels per token, per layer.
        image_size: ``(H, W)`` of the images the tokens came from.
    """

    layers: list[Tensor]
    grids: list[tuple[int, int]]
    strides: list[int]
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        _check(len(self.layers) == len(self.grids) == len(self.strides),
               "VFMTokens.layers, grids and strides must have the same length")
        for j, (x, (h, w)) in enumerate(zip(self.layers, self.grids)):
            _check(x.dim() == 4 and x.shape[2] == h * w,
                   f"VFMTokens.layers[{j}] must be [B, S, {h}*{w}, D], got {tuple(x.shape)}")

    @property
    def spec(self) -> VFMSpec:
        return VFMSpec(len(self.layers), tuple(x.shape[-1] for x in self.layers),
                       tuple(tuple(g) for g in self.grids), tuple(self.strides), tuple(self.image_size))

    def grid_maps(self, j: int) -> Tensor:
        """Layer ``j`` as feature maps ``[B, S, D_j, h_j, w_j]``."""
        x = self.layers[j]
        h, w = self.grids[j]
        return x.transpose(-1, -2).reshape(*x.shape[:2], x.shape[-1], h, w)


class VFM(nn.Module):
    """Base class for vision-foundation-model plugins.

    A subclass sets ``num_layers``, ``token_dims``, ``patch_size`` and implements
    :meth:`forward_tokens`; this class supplies the frozen behaviour and input checks.

    Frozen (the default): parameters have ``requires_grad=False``, the module stays in
    eval mode whatever ``.train()`` is called with, and the forward runs under
    ``torch.no_grad()`` so no autograd graph is built. ``frozen=False`` makes every
    parameter trainable (full fine-tuning; costly).

    ``compute_dtype``: ``"auto"`` (default: bf16 where the device computes it natively, float32 elsewhere;
    :mod:`vg3s.system.precision`), ``"bfloat16"`` or ``"float32"``; bf16 means autocast for the forward (frozen
    or not) and, for a frozen VFM, ``nn.Linear`` / ``nn.Conv2d`` weights stored in bf16 (:meth:`apply_compute_dtype`).
    ``auto`` is resolved for the CPU at construction and again for the images' device when the VFM first sees
    another device type. The returned tokens are always float32 so adapters see one dtype.
    """

    num_layers: int
    token_dims: tuple[int, ...]
    patch_size: int
    #: input width the official model was trained at (518 for VGGT / DINOv2, 512 for DVGT / DINOv3)
    default_width: int = 518

    def __init__(self, frozen: bool = True, compute_dtype: str = "auto") -> None:
        super().__init__()
        if compute_dtype not in PRECISIONS:
            raise ContractError(f"vfm.compute_dtype must be one of {', '.join(PRECISIONS)}, got {compute_dtype!r}")
        self.frozen = frozen
        #: the setting as given (``auto`` / ``bfloat16`` / ``float32``); :attr:`compute_dtype` is what it resolved to
        self.requested_dtype = compute_dtype
        self._dtype_device = "cpu"
        self.compute_dtype = resolve_compute_dtype(compute_dtype, "cpu", "vfm.compute_dtype")

    def apply_compute_dtype(self) -> VFM:
        """Store a frozen VFM's ``nn.Linear`` / ``nn.Conv2d`` weights in :attr:`compute_dtype`.

        Autocast would otherwise re-cast every weight on every forward; norms, LayerScale, special tokens and
        position tables stay float32, so the numerics are those of autocast over float32 weights. Trainable VFMs
        keep float32 master weights (autocast casts per forward).
        """
        if self.frozen:
            dtype = torch.bfloat16 if self.compute_dtype == "bfloat16" else torch.float32
            for m in self.modules():
                if isinstance(m, (nn.Linear, nn.Conv2d)):
                    for p in (m.weight, m.bias):
                        if p is not None:
                            p.data = p.data.to(dtype)
        return self

    def _follow_device(self, device: torch.device) -> None:
        """Re-resolve ``compute_dtype: auto`` when the VFM first runs on another device type (e.g. moved to CUDA)."""
        if self.requested_dtype != "auto" or device.type == self._dtype_device:
            return
        self._dtype_device = device.type
        resolved = resolve_compute_dtype("auto", device, "vfm.compute_dtype")
        if resolved != self.compute_dtype:
            self.compute_dtype = resolved
            self.apply_compute_dtype()

    # -- frozen handling ------------------------------------------------------------
    def freeze_(self) -> VFM:
        """Apply the frozen contract; subclasses call this at the end of ``__init__``."""
        if self.frozen:
            self.requires_grad_(False)
            super().train(False)
        return self

    def train(self, mode: bool = True) -> VFM:
        return super().train(False if self.frozen else mode)

    # -- geometry -------------------------------------------------------------------
    def spec(self, image_size: tuple[int, int]) -> VFMSpec:
        """The token layout for images of ``image_size = (H, W)`` (patch-multiple sizes only).

        ViT-style default: every layer has the patch grid and the same stride; CNN
        backbones override this.
        """
        h, w = self.check_image_size(image_size)
        grid = (h // self.patch_size, w // self.patch_size)
        n = self.num_layers
        return VFMSpec(n, tuple(self.token_dims), (grid,) * n, (self.patch_size,) * n, (h, w))

    def preferred_image_size(self, native_size: tuple[int, int]) -> tuple[int, int]:
        """``(H, W)`` to resize-and-crop images of ``native_size`` to, as the official "crop" mode.

        Width becomes :attr:`default_width`; height keeps the aspect ratio, rounded to a patch
        multiple (nuScenes 900 x 1600 -> 294 x 518 for VGGT, 288 x 512 for DVGT).
        """
        p, w = self.patch_size, self.default_width
        h = max(p, round(native_size[0] * w / native_size[1] / p) * p)
        return h, w

    def check_image_size(self, image_size: tuple[int, int]) -> tuple[int, int]:
        h, w = (int(v) for v in image_size)
        p = self.patch_size
        if h % p or w % p or h < p or w < p:
            fix_h, fix_w = max(p, round(h / p) * p), max(p, round(w / p) * p)
            raise ContractError(
                f"{type(self).__name__}: image size {h}x{w} is not a multiple of the patch size {p}; "
                f"resize or crop to {fix_h}x{fix_w} (data.image_size=[{fix_h},{fix_w}])")
        return h, w

    # -- forward --------------------------------------------------------------------
    def forward(self, images: Tensor) -> VFMTokens:
        """``images [B, T, S, 3, H, W]`` in [0, 1] -> tokens of the current frame."""
        if images.dim() != 6 or images.shape[3] != 3:
            raise ContractError(f"{type(self).__name__} expects images [B, T, S, 3, H, W], "
                                f"got {tuple(images.shape)}")
        self.check_image_size(images.shape[-2:])
        self._follow_device(images.device)
        use_bf16 = self.compute_dtype == "bfloat16"
        grad = torch.is_grad_enabled() and not self.frozen
        with torch.set_grad_enabled(grad), torch.autocast(images.device.type, torch.bfloat16, enabled=use_bf16):
            tokens = self.forward_tokens(images)
        tokens.layers = [x.float() for x in tokens.layers]
        return tokens

    def forward_tokens(self, images: Tensor) -> VFMTokens:  # pragma: no cover - abstract
        raise NotImplementedError


# --------------------------------------------------------------------------- adapter
@dataclass
class FeaturePyramid:
    """Multi-scale per-camera feature maps for the decoder.

    Attributes:
        levels: ``K`` tensors ``[B, S, D, h_k, w_k]``, finest first.
        strides: input pixels per feature pixel, one per level (may be fractional).
    """

    levels: list[Tensor]
    strides: list[float]

    def __post_init__(self) -> None:
        _check(len(self.levels) > 0, "FeaturePyramid needs at least one level")
        _check(len(self.levels) == len(self.strides), "FeaturePyramid.levels and strides differ in length")
        for k, x in enumerate(self.levels):
            _check(x.dim() == 5 and x.shape[:3] == self.levels[0].shape[:3],
                   f"FeaturePyramid.levels[{k}] must be [B, S, D, h, w] with the B, S, D of level 0, "
                   f"got {tuple(x.shape)} (level 0: {tuple(self.levels[0].shape)})")

    @property
    def dim(self) -> int:
        return self.levels[0].shape[2]


@dataclass(frozen=True)
class PyramidSpec:
    """The pyramid an adapter returns, known from its :class:`VFMSpec` without a forward pass (timm's
    ``feature_info``): the decoder is built from it.

    Attributes:
        strides: input pixels per feature pixel of each level, finest first (``K`` entries).
        dim: ``D``, the channels of every level.
    """

    strides: tuple[float, ...]
    dim: int

    def __post_init__(self) -> None:
        _check(len(self.strides) > 0 and all(s > 0 for s in self.strides) and self.dim > 0,
               f"PyramidSpec needs at least one level, positive strides and dim, got {self.strides}, {self.dim}")

    @property
    def num_levels(self) -> int:
        return len(self.strides)

    def check(self, pyramid: FeaturePyramid) -> None:
        """Raise a :class:`ContractError` if ``pyramid`` is not the pyramid this spec declares."""
        got = (len(pyramid.levels), tuple(float(s) for s in pyramid.strides), pyramid.dim)
        want = (self.num_levels, tuple(float(s) for s in self.strides), self.dim)
        _check(got == want, f"the adapter declared {want[0]} levels with strides {want[1]} and dim {want[2]} "
                            f"(Adapter.pyramid) but returned {got[0]} levels with strides {got[1]} and dim {got[2]}")


class Adapter(nn.Module):
    """Base class for adapter plugins: ``VFMTokens -> FeaturePyramid``.

    Built as ``Adapter(spec=VFMSpec, out_dim=D, **config)``; every parameter is trainable. A subclass
    declares the pyramid it returns in :attr:`pyramid` (from the ``spec`` alone, no forward pass) and implements
    :meth:`forward`.

    Calling the adapter (``adapter(tokens)``) first checks the tokens against the spec it was built for
    (:meth:`check_tokens`: layer count, widths and grids), as :class:`VFM` checks images, and raises a
    :class:`ContractError` naming both layouts; so ``forward`` needs no input checks of its own and may assume
    tokens laid out as :attr:`in_spec`.
    """

    def __init__(self, spec: VFMSpec, out_dim: int) -> None:
        super().__init__()
        self.in_spec = spec
        self.out_dim = int(out_dim)

    def __call__(self, tokens: VFMTokens, *args: Any, **kwargs: Any) -> FeaturePyramid:
        self.check_tokens(tokens)
        return super().__call__(tokens, *args, **kwargs)

    def check_tokens(self, tokens: VFMTokens) -> None:
        """Raise a :class:`ContractError` if ``tokens`` do not match the spec built for (run on every call)."""
        name = type(self).__name__
        if not isinstance(tokens, VFMTokens):
            raise ContractError(f"{name} takes vg3s.interfaces.VFMTokens, got {type(tokens).__name__}")
        want = self.in_spec
        got_dims = tuple(x.shape[-1] for x in tokens.layers)
        got_grids = tuple(tuple(g) for g in tokens.grids)
        if (len(tokens.layers), got_dims, got_grids) == (want.num_layers, tuple(want.token_dims),
                                                         tuple(tuple(g) for g in want.grids)):
            return
        if len(tokens.layers) != want.num_layers:
            what = f"{len(tokens.layers)} token layers, expected {want.num_layers}"
        elif got_dims != tuple(want.token_dims):
            j = next(j for j, (a, b) in enumerate(zip(got_dims, want.token_dims)) if a != b)
            what = f"layer {j} has width {got_dims[j]}, expected {want.token_dims[j]}"
        else:
            j = next(j for j, (a, b) in enumerate(zip(got_grids, want.grids)) if tuple(a) != tuple(b))
            what = f"layer {j} has grid {got_grids[j]}, expected {tuple(want.grids[j])}"
        raise ContractError(
            f"{name}: {what}: it was built for {want.num_layers} layers, dims {tuple(want.token_dims)}, grids "
            f"{tuple(tuple(g) for g in want.grids)} but got {len(tokens.layers)} layers, dims {got_dims}, grids "
            f"{got_grids}; rebuild the adapter for this VFM / image size")

    @property
    def pyramid(self) -> PyramidSpec:
        """The levels, strides and width :meth:`forward` returns for tokens of :attr:`in_spec`."""
        raise NotImplementedError(f"{type(self).__name__} must declare its output as the `pyramid` property "
                                  "(a vg3s.interfaces.PyramidSpec of its level strides and out_dim)")

    def forward(self, tokens: VFMTokens) -> FeaturePyramid:  # pragma: no cover - abstract
        raise NotImplementedError


# --------------------------------------------------------------------------- Gaussians
@dataclass
class GaussianSet:
    """Semantic 3D Gaussians in the LiDAR frame.

    Attributes:
        means: ``[B, J, 3]`` metres.
        scales: ``[B, J, 3]`` metres (standard deviations along the local axes).
        rotations: ``[B, J, 4]`` unit quaternions ``(w, x, y, z)``.
        opacities: ``[B, J]`` in [0, 1].
        semantics: ``[B, J, C]`` class logits (``C = 17`` for GaussianFormer-2: noise + 16 classes).
    """

    means: Tensor
    scales: Tensor
    rotations: Tensor
    opacities: Tensor
    semantics: Tensor

    def __post_init__(self) -> None:
        _check(self.means.dim() == 3, f"GaussianSet.means must be [B, J, 3], got {list(self.means.shape)}")
        b, j = self.means.shape[:2]
        for name, shape in (("means", (b, j, 3)), ("scales", (b, j, 3)), ("rotations", (b, j, 4)),
                            ("opacities", (b, j))):
            got = tuple(getattr(self, name).shape)
            _check(got == shape, f"GaussianSet.{name} must be {list(shape)}, got {list(got)}")
        _check(self.semantics.dim() == 3 and tuple(self.semantics.shape[:2]) == (b, j),
               f"GaussianSet.semantics must be [{b}, {j}, C], got {list(self.semantics.shape)}")

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[1]

    def check_finite(self) -> None:
        """Raise a :class:`ContractError` naming the first non-finite field (when :mod:`vg3s.ops.checks` runs:
        each check is a host synchronisation)."""
        from vg3s.ops.checks import check_finite  # lazy: vg3s.ops imports this module

        for name in ("means", "scales", "rotations", "opacities", "semantics"):
            check_finite(getattr(self, name), f"GaussianSet.{name}", "the decoder diverged (lower the learning "
                         "rate or enable gradient clipping)")
