"""Sparse 3D convolution self-encoding over voxelized Gaussian means (reference ``SparseConv3D``).

The Gaussian means are voxelized on a ``spconv_voxel_size`` grid (1.0 m -> 100 x 100 x 8 for the paper's
range), passed through ``spconv_layers`` x [SubMConv3d k=5, LayerNorm, ReLU] and a Linear
(``use_multi_layer=True, use_out_proj=True``), and every Gaussian reads the output of its voxel.

Duplicates: several Gaussians often share a voxel. The reference hands the duplicated coordinates to
``spconv`` unchanged, whose hash table then keeps one arbitrary row per coordinate. Here the features of
the Gaussians in a voxel are **averaged** into one active site, the convolution runs on the unique sites,
and the result is scattered back, so the output does not depend on the order of the Gaussians and equals
a dense ``Conv3d`` on the mean-voxelized grid read at the active sites.

Active sites are keyed ``((b X + x) Y + y) Z + z``, sorted, and the ``k^3`` neighbour lookups done in a
dense key -> site table (by ``searchsorted`` when the grid is too large for one): a "rulebook" built once per
call, on the sites' device, and shared by the stacked layers. Each layer is :func:`vg3s.ops.spconv.submconv`
over it (the native kernel of the device, or one gather, ``k^3`` matmuls on the matched pairs and one
``index_add_``).
The weight uses ``nn.Conv3d``'s layout ``[C_out, C_in, k, k, k]`` (``spconv`` 2.x stores
``[C_out, k, k, k, C_in]``, a permute away), so an ``spconv.SubMConv3d`` fed the same unique sites gives
the same result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from vg3s.ops.spconv import submconv

__all__ = ["Voxelization", "voxelize", "Rulebook", "build_rulebook", "SubMConv3d", "SparseConvEncoder"]


@dataclass
class Voxelization:
    """Unique active sites of a batch of points.

    Attributes:
        keys: ``[N]`` sorted int64 site keys ``((b X + x) Y + y) Z + z``.
        coords: ``[N, 4]`` ``(b, x, y, z)`` of each site.
        inverse: ``[B * J]`` site of each point.
        shape: ``(X, Y, Z)`` grid size.
        batch_size: ``B`` (keys are below ``B X Y Z``).
    """

    keys: Tensor
    coords: Tensor
    inverse: Tensor
    shape: tuple[int, int, int]
    batch_size: int

    @property
    def num_sites(self) -> int:
        return self.keys.shape[0]

    def pool(self, values: Tensor) -> Tensor:
        """Mean of ``values [B * J, C]`` per site -> ``[N, C]``."""
        n = self.num_sites
        total = values.new_zeros(n, values.shape[1]).index_add_(0, self.inverse, values)
        # index_add_, not bincount: bincount reads its length on the host (a synchronisation on CUDA)
        count = values.new_zeros(n).index_add_(0, self.inverse, values.new_ones(self.inverse.shape[0])).clamp(min=1)
        return total / count[:, None]


def voxelize(points: Tensor, lower: tuple[float, float, float], voxel_size: float,
             shape: tuple[int, int, int]) -> Voxelization:
    """Voxelize ``points [B, J, 3]`` (metres) with ``floor((p - lower) / voxel_size)`` clamped to the grid."""
    b, j = points.shape[:2]
    lo = points.new_tensor(lower)
    dims = torch.tensor(shape, device=points.device)
    idx = torch.floor((points.detach() - lo) / voxel_size).long().clamp(min=0).minimum(dims - 1)
    batch = torch.arange(b, device=points.device).view(b, 1).expand(b, j)
    x, y, z = idx.unbind(-1)
    keys = ((batch * shape[0] + x) * shape[1] + y) * shape[2] + z
    uniq, inverse = torch.unique(keys.reshape(-1), sorted=True, return_inverse=True)
    coords = torch.stack(_unkey(uniq, shape), dim=1)
    return Voxelization(uniq, coords, inverse, shape, b)


def _unkey(keys: Tensor, shape: tuple[int, int, int]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    x_, y_, z_ = shape
    z = keys % z_
    y = (keys // z_) % y_
    x = (keys // (z_ * y_)) % x_
    return keys // (z_ * y_ * x_), x, y, z


@dataclass
class Rulebook:
    """Neighbour pairs of a sub-manifold convolution, grouped by kernel offset.

    Attributes:
        out_rows, in_rows: ``[M]`` site pairs, ``in = out + offset``; all pairs of offset ``o`` are contiguous
            and sorted by ``out_rows`` (the native kernels rely on both).
        start: ``[k^3 + 1]`` int64 offset of each kernel offset's first pair (row-major over the kernel
            indices ``(i, j, l)``), on the sites' device.
    """

    out_rows: Tensor
    in_rows: Tensor
    start: Tensor


#: largest ``B X Y Z`` looked up in a dense table (int64: 128 MiB); larger grids binary-search the sorted keys
DENSE_LOOKUP_MAX = 1 << 24


def build_rulebook(vox: Voxelization, kernel_size: int, dense_max: int = DENSE_LOOKUP_MAX) -> Rulebook:
    """Find, for every kernel offset, the active sites whose neighbour at that offset is also active.

    Both lookups give the same rulebook; the table costs one scatter and one gather where ``searchsorted`` does
    a binary search per query (``benchmarks/RESULTS.md``, ``## Demo step``). No host synchronisation beyond
    ``nonzero``'s (the pair count is data-dependent)."""
    r = kernel_size // 2
    dev = vox.keys.device
    x_, y_, z_ = vox.shape
    delta = torch.arange(-r, r + 1, device=dev)
    # per axis, whether coordinate + delta stays on the grid: [k, N]; a neighbour is inside when all three are
    ok = [((c[None] + delta[:, None]) >= 0) & ((c[None] + delta[:, None]) < n)
          for c, n in zip(vox.coords[:, 1:].unbind(1), vox.shape)]
    inside = (ok[0][:, None, None] & ok[1][None, :, None] & ok[2][None, None, :]).reshape(-1, vox.num_sites)
    # an inside neighbour's key is the site's key plus the offset's, row-major over the kernel indices (i, j, l)
    step = ((delta[:, None, None] * y_ + delta[None, :, None]) * z_ + delta[None, None, :]).reshape(-1)  # [k^3]
    nkeys = vox.keys[None] + step[:, None]  # [k^3, N]
    cells = vox.batch_size * x_ * y_ * z_
    if cells <= dense_max:
        table = torch.full((cells,), -1, dtype=torch.long, device=dev)
        table[vox.keys] = torch.arange(vox.num_sites, device=dev)
        pos = table[torch.where(inside, nkeys, 0)]
        found = inside & (pos >= 0)  # [k^3, N]
    else:
        pos = torch.searchsorted(vox.keys, nkeys.clamp(min=0)).clamp(max=max(vox.num_sites - 1, 0))
        found = inside & (vox.keys[pos] == nkeys)
    off_idx, out_rows = found.nonzero(as_tuple=True)  # sorted by offset
    start = torch.searchsorted(off_idx, torch.arange(step.shape[0] + 1, device=off_idx.device))
    return Rulebook(out_rows, pos[off_idx, out_rows], start)


class SubMConv3d(nn.Module):
    """Sub-manifold 3D convolution (outputs only at active sites), bias included as in ``spconv``.

    Args:
        in_channels, out_channels: widths.
        kernel_size: odd cube size ``k``.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Conv3d's default initialisation
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        bound = 1.0 / math.sqrt(self.weight[0].numel())
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor, rules: Rulebook) -> Tensor:
        """``x [N, C_in]`` site features -> ``[N, C_out]`` (:func:`vg3s.ops.spconv.submconv`)."""
        # the weight dtype (float32) even under autocast: the k^3 per-offset matmuls are small, and on CPU a
        # bf16 matmul of ~13 x 64 x 64 costs ~45 us of fixed overhead against ~2 us in float32
        with torch.autocast(x.device.type, enabled=False):
            return submconv(x.to(self.weight.dtype), self.weight, self.bias, rules.start, rules.out_rows,
                            rules.in_rows)


class SparseConvEncoder(nn.Module):
    """``layers`` x [SubMConv3d, LN, ReLU] + Linear over the voxelized Gaussian means: ``[B, J, D] -> [B, J, D]``.

    Args:
        dim: ``D``.
        pc_range: metres; the grid covers it with ``ceil(extent / voxel_size)`` voxels per axis.
        voxel_size: voxel edge (reference 1.0 m).
        kernel_size: (5).
        layers: (3).
    """

    def __init__(self, dim: int, pc_range: tuple[float, ...], voxel_size: float, kernel_size: int = 5,
                 layers: int = 3) -> None:
        super().__init__()
        self.lower = tuple(float(v) for v in pc_range[:3])
        self.voxel_size = float(voxel_size)
        self.shape = tuple(max(1, math.ceil((pc_range[a + 3] - pc_range[a]) / voxel_size - 1e-6)) for a in range(3))
        self.kernel_size = kernel_size
        self.convs = nn.ModuleList(SubMConv3d(dim, dim, kernel_size) for _ in range(layers))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(layers))
        self.output_proj = nn.Linear(dim, dim)

    def forward(self, feature: Tensor, means: Tensor) -> Tensor:
        """``feature [B, J, D]``, ``means [B, J, 3]`` metres -> ``[B, J, D]``."""
        b, j, d = feature.shape
        vox = voxelize(means, self.lower, self.voxel_size, self.shape)  # type: ignore[arg-type]
        rules = build_rulebook(vox, self.kernel_size)
        x = vox.pool(feature.reshape(b * j, d))
        for conv, norm in zip(self.convs, self.norms):
            x = torch.relu(norm(conv(x, rules)))
        return self.output_proj(x[vox.inverse]).view(b, j, d)
