"""The values that flow between the plugins and what they declare up front: a VFM's tokens (``N`` layers
``[B, S, L_j, D_j]``) and an adapter's pyramid (``K`` levels ``[B, S, D, h_k, w_k]``)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from .checks import check

__all__ = ["VFMSpec", "VFMTokens", "PyramidSpec", "FeaturePyramid"]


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
        check(len(self.token_dims) == n and len(self.grids) == n and len(self.strides) == n,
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
        check(len(self.layers) == len(self.grids) == len(self.strides),
              "VFMTokens.layers, grids and strides must have the same length")
        for j, (x, (h, w)) in enumerate(zip(self.layers, self.grids)):
            check(x.dim() == 4 and x.shape[2] == h * w,
                  f"VFMTokens.layers[{j}] must be [B, S, {h}*{w}, D], got {tuple(x.shape)}")

    @property
    def spec(self) -> VFMSpec:
        return VFMSpec(len(self.layers), tuple(x.shape[-1] for x in self.layers),
                       tuple(tuple(g) for g in self.grids), tuple(self.strides), tuple(self.image_size))

    def to(self, device: torch.device | str, non_blocking: bool = False) -> VFMTokens:
        return replace(self, layers=[x.to(device, non_blocking=non_blocking) for x in self.layers])

    def pin_memory(self) -> VFMTokens:
        return replace(self, layers=[x.pin_memory() for x in self.layers])

    def grid_maps(self, j: int) -> Tensor:
        """Layer ``j`` as feature maps ``[B, S, D_j, h_j, w_j]``."""
        x = self.layers[j]
        h, w = self.grids[j]
        return x.transpose(-1, -2).reshape(*x.shape[:2], x.shape[-1], h, w)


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
        check(len(self.levels) > 0, "FeaturePyramid needs at least one level")
        check(len(self.levels) == len(self.strides), "FeaturePyramid.levels and strides differ in length")
        for k, x in enumerate(self.levels):
            check(x.dim() == 5 and x.shape[:3] == self.levels[0].shape[:3],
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
        check(len(self.strides) > 0 and all(s > 0 for s in self.strides) and self.dim > 0,
              f"PyramidSpec needs at least one level, positive strides and dim, got {self.strides}, {self.dim}")

    @property
    def num_levels(self) -> int:
        return len(self.strides)

    def check(self, pyramid: FeaturePyramid) -> None:
        """Raise a :class:`ContractError` if ``pyramid`` is not the pyramid this spec declares."""
        got = (len(pyramid.levels), tuple(float(s) for s in pyramid.strides), pyramid.dim)
        want = (self.num_levels, tuple(float(s) for s in self.strides), self.dim)
        check(got == want, f"the adapter declared {want[0]} levels with strides {want[1]} and dim {want[2]} "
                           f"(Adapter.pyramid) but returned {got[0]} levels with strides {got[1]} and dim {got[2]}")
