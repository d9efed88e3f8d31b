"""A naive, chunked, plain-autograd PyTorch version of the probabilistic splatting, for benchmarks only.

It is the straightforward CPU translation of the reference ``localagg_prob`` op (``shared/reference/
gaussianformer2.md`` section 2): ``Sigma`` is built as ``R^T S^2 R`` and inverted numerically, each chunk of
Gaussians enumerates the full cube of its largest radius, masks it and scatters with ``index_add``. Autograd
keeps every chunk's pairs alive for the backward, which is why its backward does not fit in memory at paper
scale.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from vg3s.interfaces import VoxelGrid
from vg3s.occupancy.anchors import quaternion_to_rotation

__all__ = ["naive_splat"]


def naive_splat(means: Tensor, scales: Tensor, rotations: Tensor, opacities: Tensor, semantics: Tensor,
                grid: VoxelGrid, k: float = 4.0, chunk: int = 256) -> Tensor:
    """One sample: ``means/scales [J, 3]``, ``rotations [J, 4]``, ``opacities [J]``, ``semantics [J, C]`` ->
    ``[X, Y, Z, C + 1]`` probabilities."""
    nx, ny, nz = grid.shape
    n_ch = semantics.shape[1]
    lower = torch.tensor(grid.lower, dtype=means.dtype)
    shape = torch.tensor(grid.shape)
    rot = quaternion_to_rotation(rotations)
    sigma = rot.transpose(-1, -2) @ torch.diag_embed(scales ** 2) @ rot
    cov_inv = torch.linalg.inv(sigma)
    norm = (2 * math.pi) ** -1.5 * torch.sqrt(torch.linalg.det(cov_inv)) * opacities
    sem = torch.softmax(semantics, dim=-1)
    centre = torch.floor((means.detach() - lower) / grid.voxel_size).long()
    radius = torch.ceil(scales.detach().amax(-1) * k / grid.voxel_size).clamp(min=1).long()

    n_vox = nx * ny * nz
    log_t = means.new_zeros(n_vox)
    prob = means.new_zeros(n_vox)
    acc = means.new_zeros(n_vox, n_ch)
    for s in range(0, means.shape[0], chunk):
        sl = slice(s, s + chunk)
        r = int(radius[sl].max())
        ax = torch.arange(-r, r + 1)
        off = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
        vox = centre[sl, None, :] + off                                    # [n, K, 3]
        valid = ((vox >= 0) & (vox < shape)).all(-1) & (off.abs().amax(-1) <= radius[sl, None])
        vox = torch.where(valid[..., None], vox, 0)
        d = means[sl, None, :] - ((vox.to(means.dtype) + 0.5) * grid.voxel_size + lower)
        e = torch.exp(-0.5 * torch.einsum("nki,nij,nkj->nk", d, cov_inv[sl], d)) * valid
        p = norm[sl, None] * e
        flat = ((vox[..., 0] * ny + vox[..., 1]) * nz + vox[..., 2]).reshape(-1)
        log_t = log_t.index_add(0, flat, torch.log1p(-e.clamp(max=1 - 1e-7)).reshape(-1))
        prob = prob.index_add(0, flat, p.reshape(-1))
        acc = acc.index_add(0, flat, (p[..., None] * sem[sl, None, :]).reshape(-1, n_ch))
    alpha = 1 - torch.exp(log_t)
    mix = torch.where(prob[:, None] > 1e-9, acc / prob.clamp(min=1e-9)[:, None], 1.0 / n_ch)
    return torch.cat([mix * alpha[:, None], 1 - alpha[:, None]], -1).view(nx, ny, nz, n_ch + 1)
