"""The batch container every dataset yields and every model reads (``B`` samples, ``T`` frames, ``S`` cameras)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

from .checks import check
from .labels import IGNORE_INDEX
from .tokens import VFMTokens

__all__ = ["MultiViewBatch"]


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
        tokens: the frozen VFM's tokens of ``images``, when the data-loader workers computed them
            (``train.vfm_in_workers``: :mod:`vg3s.engine.data`); the model then skips its VFM. ``None`` from
            datasets.
    """

    images: Tensor
    lidar2img: Tensor
    occupancy: Tensor | None = None
    meta: list[dict[str, Any]] = field(default_factory=list)
    mask: Tensor | None = None
    tokens: VFMTokens | None = None

    def __post_init__(self) -> None:
        check(self.images.dim() == 6 and self.images.shape[3] == 3,
              f"MultiViewBatch.images must be [B, T, S, 3, H, W], got {tuple(self.images.shape)}")
        b, t, s = self.images.shape[:3]
        check(tuple(self.lidar2img.shape) == (b, t, s, 4, 4),
              f"MultiViewBatch.lidar2img must be [{b}, {t}, {s}, 4, 4], got {tuple(self.lidar2img.shape)}")
        check(self.images.is_floating_point(),
              f"MultiViewBatch.images must be float in [0, 1], got {self.images.dtype}")
        if self.occupancy is not None:
            check(self.occupancy.dim() == 4 and self.occupancy.shape[0] == b,
                  f"MultiViewBatch.occupancy must be [{b}, X, Y, Z], got {tuple(self.occupancy.shape)}")
            check(not self.occupancy.is_floating_point(),
                  f"MultiViewBatch.occupancy must hold integer labels, got {self.occupancy.dtype}")
        check(not self.meta or len(self.meta) == b,
              f"MultiViewBatch.meta has {len(self.meta)} entries for {b} samples")
        if self.mask is not None:
            check(self.occupancy is not None and self.mask.shape == self.occupancy.shape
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
        occ, mask, tokens = (None if t is None else t.pin_memory() for t in (self.occupancy, self.mask, self.tokens))
        return replace(self, images=self.images.pin_memory(), lidar2img=self.lidar2img.pin_memory(), occupancy=occ,
                       mask=mask, tokens=tokens)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> MultiViewBatch:
        occ, mask, tokens = (None if t is None else t.to(device, non_blocking=non_blocking)
                             for t in (self.occupancy, self.mask, self.tokens))
        return replace(self, images=self.images.to(device, non_blocking=non_blocking),
                       lidar2img=self.lidar2img.to(device, non_blocking=non_blocking), occupancy=occ, mask=mask,
                       tokens=tokens)
