"""Probabilistic Gaussian-to-voxel splatting (GaussianFormer-2 ``localagg_prob``), memory-bounded on CPU.

Follows the reference CUDA op as coded (see ``shared/reference/gaussianformer2.md`` section 2). For a
Gaussian ``i`` with mean ``m``, scales ``s``, rotation ``R = R(q)``, opacity ``a`` and semantic logits:

* ``Sigma = R^T S^2 R`` so ``Sigma^-1 = R^T S^-2 R`` and ``sqrt(det Sigma^-1) = 1 / (s_x s_y s_z)``;
* it reaches the cube of voxels ``floor((m - lower) / voxel) +- r`` with ``r = max(1, ceil(k max(s) / voxel))``
  (``k = scale_multiplier``, scales detached), intersected with the grid (an outside Gaussian whose cube
  misses the grid contributes nothing);
* at a voxel centre ``x``: ``E_i = exp(-1/2 d^T Sigma^-1 d)`` with ``d = m - x`` and
  ``p_i = (2 pi)^-3/2 sqrt(det Sigma^-1) E_i a_i``;
* occupancy ``alpha = 1 - prod_i (1 - E_i)`` (opacity is not used here, as in the reference), semantics
  ``sem = sum p_i c_i / sum p_i`` with ``c_i = softmax(logits_i)`` and ``[1/C] * C`` when ``sum p_i <= 1e-9``;
* output ``cat(sem * alpha, 1 - alpha)``: ``C + 1 = 18`` probabilities, index 17 = empty.

The gradient is the exact one of these formulas, except ``d alpha / d E_i = (1 - alpha) / (1 - E_i + 1e-9)``
which is the reference backward's guarded form. It reaches scales and rotations by autograd through
``Sigma^-1`` and the density normalisation.

Two interchangeable backends compute the same thing without ever storing Gaussian-voxel pairs (the
backward recomputes them), so memory is ``O(voxels + Gaussians)``:

* ``"compiled"``: a C++ kernel (``csrc/splat_cpu.cpp``) built on first use with the system compiler into
  ``$VG3S_CACHE_DIR`` (default ``~/.cache/vg3s``) and loaded with ctypes (:mod:`vg3s.occupancy.kernels`);
  float32 and float64, CPU only.
* ``"torch"``: chunked pure PyTorch (any device, any float dtype); the automatic fallback when the
  kernel cannot be built, with a one-time warning.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from vg3s.interfaces import ContractError, GaussianSet, VoxelGrid
from vg3s.occupancy.anchors import quaternion_to_rotation
from vg3s.occupancy.kernels import BACKENDS, KERNEL_DTYPES, dtype_suffix, load_library, use_compiled

__all__ = ["splat_occupancy", "kernel_available", "SPLAT_BACKENDS"]

SPLAT_BACKENDS = BACKENDS
#: below this total probability a voxel gets uniform semantics (reference ``prob_sum > 1e-9``)
PROB_EPS = 1e-9
#: Gaussian-voxel pairs per chunk of the PyTorch backend (about 100 bytes each at its peak)
_TORCH_CHUNK_PAIRS = 1 << 20
# index bounds are clamped here before the int64 cast so far-away (finite) means cannot overflow
_INDEX_LIMIT = float(1 << 30)
_NORM = (2.0 * math.pi) ** -1.5


# --------------------------------------------------------------------------- Gaussian terms
@dataclass
class _Terms:
    """Per-Gaussian inputs of the splatting kernels for one sample (``J`` Gaussians, ``C`` channels)."""

    means: Tensor   # [J, 3]
    cinv: Tensor    # [J, 6] Sigma^-1 entries (xx, yy, zz, xy, yz, xz)
    weight: Tensor  # [J]    (2 pi)^-3/2 sqrt(det Sigma^-1) * opacity
    sem: Tensor     # [J, C] softmax of the semantic logits
    bounds: Tensor  # [J, 6] int32 voxel box [x0, x1) x [y0, y1) x [z0, z1), clamped to the grid


def _gaussian_terms(gaussians: GaussianSet, grid: VoxelGrid, scale_multiplier: float = 4.0) -> list[_Terms]:
    """Differentiable per-Gaussian quantities the splatting needs, one :class:`_Terms` per sample.

    Validates the input: non-finite values, non-positive scales and a bad ``scale_multiplier`` raise a
    :class:`~vg3s.interfaces.ContractError`.
    """
    gaussians.check_finite()
    if not (math.isfinite(scale_multiplier) and scale_multiplier > 0):
        raise ContractError(f"splat_occupancy: scale_multiplier must be a positive number, got {scale_multiplier}")
    if not bool((gaussians.scales > 0).all()):
        raise ContractError("GaussianSet.scales must be > 0 (a zero scale makes Sigma singular); "
                            "check the decoder's scale activation")
    dtype = torch.float64 if gaussians.means.dtype == torch.float64 else torch.float32
    with torch.autocast(gaussians.means.device.type, enabled=False):  # the kernels need uniform fp32 / fp64
        return _terms_as(gaussians, grid, scale_multiplier, dtype)


def _terms_as(gaussians: GaussianSet, grid: VoxelGrid, scale_multiplier: float, dtype: torch.dtype) -> list[_Terms]:
    means = gaussians.means.to(dtype)
    scales = gaussians.scales.to(dtype)
    rot = quaternion_to_rotation(gaussians.rotations.to(dtype))                  # [B, J, 3, 3]
    cinv_full = torch.einsum("...ki,...k,...kj->...ij", rot, scales.pow(-2), rot)  # R^T S^-2 R
    cinv = torch.stack([cinv_full[..., 0, 0], cinv_full[..., 1, 1], cinv_full[..., 2, 2],
                        cinv_full[..., 0, 1], cinv_full[..., 1, 2], cinv_full[..., 0, 2]], dim=-1)
    weight = _NORM * gaussians.opacities.to(dtype) / scales.prod(-1)
    sem = torch.softmax(gaussians.semantics.to(dtype), dim=-1)
    bounds = _voxel_boxes(means.detach(), scales.detach(), grid, scale_multiplier)
    return [_Terms(means[b], cinv[b], weight[b], sem[b], bounds[b]) for b in range(means.shape[0])]


def _voxel_boxes(means: Tensor, scales: Tensor, grid: VoxelGrid, k: float) -> Tensor:
    """Half-open voxel boxes ``[B, J, 6]`` (int32) of the reference cube neighbourhood, clamped to the grid."""
    lower = torch.tensor(grid.lower, dtype=means.dtype, device=means.device)
    shape = torch.tensor(grid.shape, device=means.device)
    centre = torch.floor((means - lower) / grid.voxel_size).clamp(-_INDEX_LIMIT, _INDEX_LIMIT).long()
    radius = torch.ceil(scales.amax(-1) * k / grid.voxel_size).clamp(1, _INDEX_LIMIT).long().unsqueeze(-1)
    lo = torch.minimum((centre - radius).clamp(min=0), shape)
    hi = torch.minimum((centre + radius + 1).clamp(min=0), shape)
    return torch.stack([lo, hi], dim=-1).flatten(-2).to(torch.int32)


# --------------------------------------------------------------------------- public entry point
def splat_occupancy(gaussians: GaussianSet, grid: VoxelGrid, scale_multiplier: float = 4.0,
                    backend: str = "auto") -> Tensor:
    """Splat semantic Gaussians into occupancy probabilities.

    Args:
        gaussians: ``means/scales [B, J, 3]``, ``rotations [B, J, 4]``, ``opacities [B, J]``,
            ``semantics [B, J, C]`` logits (``C = 17``: noise + 16 classes).
        grid: the voxel grid (paper: 200 x 200 x 16 of 0.5 m).
        scale_multiplier: ``k`` of the cube radius ``ceil(k max(s) / voxel)`` (reference: 4).
        backend: ``"auto"`` (compiled kernel on CPU when it builds, else PyTorch), ``"compiled"`` or ``"torch"``.

    Returns:
        ``[B, X, Y, Z, C + 1]`` probabilities, last channel = empty; float64 for float64 input, else float32.
        Differentiable w.r.t. means, scales, rotations, opacities and semantics.
    """
    use_kernel = use_compiled(backend, gaussians.means.device, "splat_occupancy")
    outs = []
    for t in _gaussian_terms(gaussians, grid, scale_multiplier):
        outs.append(_Splat.apply(t.means, t.cinv, t.weight, t.sem, t.bounds, grid, use_kernel))
    return torch.stack(outs) if len(outs) > 1 else outs[0].unsqueeze(0)  # B = 1: no 46 MB copy


class _Splat(torch.autograd.Function):
    """One sample: (means, Sigma^-1 entries, weights, semantics) -> ``[X, Y, Z, C + 1]``; backward recomputes."""

    @staticmethod
    def forward(ctx, means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor,
                grid: VoxelGrid, use_kernel: bool) -> Tensor:
        args = (means.contiguous(), cinv.contiguous(), weight.contiguous(), sem.contiguous(), bounds.contiguous())
        out, state = (_kernel_forward if use_kernel else _torch_forward)(*args, grid)
        ctx.save_for_backward(*args, state)
        ctx.grid, ctx.use_kernel = grid, use_kernel
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        *args, state = ctx.saved_tensors
        fn = _kernel_backward if ctx.use_kernel else _torch_backward
        g_means, g_cinv, g_weight, g_sem = fn(*args, state, grad_out.contiguous(), ctx.grid)
        return g_means, g_cinv, g_weight, g_sem, None, None, None


# --------------------------------------------------------------------------- PyTorch backend
def _pair_chunks(bounds: Tensor, max_pairs: int):
    """Yield ``(gaussian index [n], voxel index [n, 3])`` for every Gaussian-voxel pair, ``<= max_pairs`` at a time
    (more only when one Gaussian alone has more voxels)."""
    lo = bounds[:, 0::2].long()
    ext = (bounds[:, 1::2].long() - lo).clamp(min=0)
    vol = ext.prod(-1)
    ends = vol.cumsum(0)
    start, total = 0, len(vol)
    while start < total:
        base = int(ends[start - 1]) if start else 0
        stop = max(start + 1, int(torch.searchsorted(ends, base + max_pairs, right=True)))
        idx = torch.arange(start, stop, device=bounds.device)
        v = vol[start:stop]
        gi = torch.repeat_interleave(idx, v)
        if gi.numel():
            first = torch.repeat_interleave(ends[start:stop] - v - base, v)  # each Gaussian's first pair
            local = torch.arange(gi.numel(), device=bounds.device) - first
            e = ext.index_select(0, gi)
            iz = local % e[:, 2]
            rest = local // e[:, 2]
            yield gi, lo.index_select(0, gi) + torch.stack([rest // e[:, 1], rest % e[:, 1], iz], dim=-1)
        start = stop


def _pair_geometry(means: Tensor, cinv: Tensor, gi: Tensor, vox: Tensor, grid: VoxelGrid):
    """``d = m - centre`` ``[n, 3]``, ``E`` ``[n]`` and the flat voxel index ``[n]`` of a chunk of pairs."""
    lower = torch.tensor(grid.lower, dtype=means.dtype, device=means.device)
    d = means.index_select(0, gi) - ((vox.to(means.dtype) + 0.5) * grid.voxel_size + lower)
    c = cinv.index_select(0, gi)
    dx, dy, dz = d.unbind(-1)
    q = (c[:, 0] * dx * dx + c[:, 1] * dy * dy + c[:, 2] * dz * dz
         + 2.0 * (c[:, 3] * dx * dy + c[:, 4] * dy * dz + c[:, 5] * dx * dz))
    _, ny, nz = grid.shape
    return d, torch.exp(-0.5 * q), (vox[:, 0] * ny + vox[:, 1]) * nz + vox[:, 2]


def _torch_forward(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor,
                   grid: VoxelGrid) -> tuple[Tensor, Tensor]:
    """Returns ``out [X, Y, Z, C + 1]`` and ``state [V, C + 2] = (sem, alpha, P)`` per voxel."""
    n_vox, n_ch = math.prod(grid.shape), sem.shape[1]
    log_t = means.new_zeros(n_vox)
    prob = means.new_zeros(n_vox)
    acc = means.new_zeros(n_vox, n_ch)
    for gi, vox in _pair_chunks(bounds, _TORCH_CHUNK_PAIRS):
        _, e, flat = _pair_geometry(means, cinv, gi, vox, grid)
        p = weight.index_select(0, gi) * e
        log_t.index_add_(0, flat, torch.log1p(-e))
        prob.index_add_(0, flat, p)
        acc.index_add_(0, flat, p.unsqueeze(-1) * sem.index_select(0, gi))
    alpha = 1.0 - torch.exp(log_t)
    mix = torch.where((prob > PROB_EPS).unsqueeze(-1), acc / prob.clamp(min=PROB_EPS).unsqueeze(-1), 1.0 / n_ch)
    out = torch.cat([mix * alpha.unsqueeze(-1), (1.0 - alpha).unsqueeze(-1)], dim=-1)
    state = torch.cat([mix, alpha.unsqueeze(-1), prob.unsqueeze(-1)], dim=-1)
    return out.view(*grid.shape, n_ch + 1), state


def _voxel_adjoints(state: Tensor, grad: Tensor, n_ch: int) -> tuple[Tensor, Tensor, Tensor]:
    """Per-voxel backward coefficients from ``state (sem, alpha, P)`` and ``grad [V, C + 1]``.

    ``A = g_sem * alpha / P`` ``[V, C]`` and ``B = A . sem`` give ``dL/dp_i = A . c_i - B``;
    ``H = dL/dalpha * (1 - alpha)`` gives ``dL/dE_i`` through ``alpha`` as ``H / (1 - E_i + 1e-9)``.
    """
    mix, alpha, prob = state[:, :n_ch], state[:, n_ch], state[:, n_ch + 1]
    g_alpha = (grad[:, :n_ch] * mix).sum(-1) - grad[:, n_ch]
    scale = torch.where(prob > PROB_EPS, alpha / prob.clamp(min=PROB_EPS), 0.0)  # uniform fallback: no gradient
    a = grad[:, :n_ch] * scale.unsqueeze(-1)
    return a, (a * mix).sum(-1), g_alpha * (1.0 - alpha)


def _torch_backward(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor, state: Tensor,
                    grad_out: Tensor, grid: VoxelGrid) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    n_ch = sem.shape[1]
    a, b, h = _voxel_adjoints(state, grad_out.reshape(-1, n_ch + 1), n_ch)
    g_d = torch.zeros_like(means)  # sum of dL/dq * d; dL/dm = 2 Sigma^-1 g_d
    g_cinv = torch.zeros_like(cinv)
    g_weight = torch.zeros_like(weight)
    g_sem = torch.zeros_like(sem)
    for gi, vox in _pair_chunks(bounds, _TORCH_CHUNK_PAIRS):
        d, e, flat = _pair_geometry(means, cinv, gi, vox, grid)
        a_p = a.index_select(0, flat)
        w = weight.index_select(0, gi)
        dl_dp = (a_p * sem.index_select(0, gi)).sum(-1) - b.index_select(0, flat)
        g_weight.index_add_(0, gi, dl_dp * e)
        g_sem.index_add_(0, gi, (w * e).unsqueeze(-1) * a_p)
        g_q = -0.5 * e * (h.index_select(0, flat) / (1.0 - e + 1e-9) + w * dl_dp)
        dx, dy, dz = d.unbind(-1)
        g_d.index_add_(0, gi, g_q.unsqueeze(-1) * d)
        g_cinv.index_add_(0, gi, g_q.unsqueeze(-1) * torch.stack(
            [dx * dx, dy * dy, dz * dz, 2.0 * dx * dy, 2.0 * dy * dz, 2.0 * dx * dz], dim=-1))
    return 2.0 * _sym_matvec(cinv, g_d), g_cinv, g_weight, g_sem


def _sym_matvec(c: Tensor, v: Tensor) -> Tensor:
    """``Sigma^-1 v`` for 6-entry symmetric matrices ``c [J, 6]`` and vectors ``v [J, 3]``."""
    x, y, z = v.unbind(-1)
    return torch.stack([c[:, 0] * x + c[:, 3] * y + c[:, 5] * z,
                        c[:, 3] * x + c[:, 1] * y + c[:, 4] * z,
                        c[:, 5] * x + c[:, 4] * y + c[:, 2] * z], dim=-1)


# --------------------------------------------------------------------------- compiled backend


def kernel_available() -> bool:
    """Whether the compiled CPU kernel is built (building it on the first call)."""
    return load_library() is not None


def _kernel_call(name: str, means: Tensor, sem: Tensor, grid: VoxelGrid, tensors: list[Tensor]) -> None:
    # the C side trusts these pointers: insist on the layout it assumes
    for t in tensors:
        want = torch.int32 if t.dtype == torch.int32 else means.dtype
        if t.dtype != want or not t.is_contiguous() or t.device.type != "cpu" or means.dtype not in KERNEL_DTYPES:
            raise RuntimeError(f"splatting kernel: bad argument {t.dtype} {tuple(t.shape)} on {t.device} "
                               f"(expected contiguous CPU {means.dtype} in float32/float64)")
    suffix = dtype_suffix(means)
    x, y, z = grid.shape
    lower = (ctypes.c_double * 3)(*grid.lower)
    fn = getattr(load_library(), f"vg3s_splat_{name}_{suffix}")
    fn(means.shape[0], sem.shape[1], x, y, z, lower, float(grid.voxel_size),
       *[t.data_ptr() for t in tensors], torch.get_num_threads())


def _kernel_forward(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor,
                    grid: VoxelGrid) -> tuple[Tensor, Tensor]:
    """Returns ``out [X, Y, Z, C + 1]`` and the flat state ``(sem, alpha, P)`` in the kernel's padded layout."""
    x, y, z = grid.shape
    n_ch = sem.shape[1]
    out = means.new_empty(x, y, z, n_ch + 1)
    state = means.new_empty(load_library().vg3s_splat_state_numel(n_ch, x, y, z))
    _kernel_call("forward", means, sem, grid, [means, cinv, weight, sem, bounds, out, state])
    return out, state


def _kernel_backward(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor, state: Tensor,
                     grad_out: Tensor, grid: VoxelGrid) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    grads = [torch.empty_like(t) for t in (means, cinv, weight, sem)]
    _kernel_call("backward", means, sem, grid, [means, cinv, weight, sem, bounds, state, grad_out.to(means.dtype),
                                                *grads])
    return tuple(grads)  # type: ignore[return-value]
