"""What the decoder works in: the voxel grid and the semantic Gaussians it predicts (``J`` Gaussians, ``C``
semantic logits)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .checks import check, check_finite

__all__ = ["VoxelGrid", "GaussianSet"]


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
        check(len(r) == 6 and v > 0, f"VoxelGrid needs 6 range values and voxel_size > 0, got {r}, {v}")
        for a in range(3):
            n = (r[a + 3] - r[a]) / v
            check(n > 0 and abs(n - round(n)) < 1e-6,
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
        check(self.means.dim() == 3, f"GaussianSet.means must be [B, J, 3], got {list(self.means.shape)}")
        b, j = self.means.shape[:2]
        for name, shape in (("means", (b, j, 3)), ("scales", (b, j, 3)), ("rotations", (b, j, 4)),
                            ("opacities", (b, j))):
            got = tuple(getattr(self, name).shape)
            check(got == shape, f"GaussianSet.{name} must be {list(shape)}, got {list(got)}")
        check(self.semantics.dim() == 3 and tuple(self.semantics.shape[:2]) == (b, j),
              f"GaussianSet.semantics must be [{b}, {j}, C], got {list(self.semantics.shape)}")

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[1]

    def check_finite(self) -> None:
        """Raise a :class:`ContractError` naming the first non-finite field (when :mod:`vg3s.contracts.checks` runs:
        each check is a host synchronisation)."""
        for name in ("means", "scales", "rotations", "opacities", "semantics"):
            check_finite(getattr(self, name), f"GaussianSet.{name}", "the decoder diverged (lower the learning "
                         "rate or enable gradient clipping)")
