"""Gaussian-to-voxel splatting of one sample: the custom op ``vg3s::splat_forward`` / ``splat_backward``.

The math (GaussianFormer-2 ``localagg_prob``; :mod:`vg3s.occupancy.splatting` derives the inputs from a
:class:`~vg3s.interfaces.GaussianSet`): Gaussian ``g`` covers the half-open voxel box ``bounds[g]``; at a
voxel centre ``x`` of it ``E_g = exp(-1/2 d^T Sigma_g^-1 d)`` (``d = m_g - x``), ``p_g = w_g E_g``;
``alpha = 1 - prod (1 - E_g)``, ``sem = sum p_g c_g / sum p_g`` (``1 / C`` when ``sum p <= 1e-9``) and
``out = [sem * alpha, 1 - alpha]``. The gradient is the exact one except the reference backward's guarded
``d alpha / d E_g = (1 - alpha) / (1 - E_g + 1e-9)``.

Every path is memory-bounded: nothing is stored per Gaussian-voxel pair (the backward recomputes ``E``
from a per-voxel state), so memory is ``O(voxels + Gaussians)``. Dispatch (:mod:`vg3s.ops.dispatch`):

* ``csrc/splat_cpu.cpp`` for float32 / float64 CPU tensors (its state is ``[X, C + 2, Y, Zp]``, ``Z``
  padded to its 16 lanes);
* :mod:`vg3s.ops.triton.splat` for float32 CUDA tensors (state ``[V, C + 2]``);
* else the chunked pure-PyTorch reference below (any device and float dtype; state ``[V, C + 2]``).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .abi import FLOATS, CFunction, call
from .decl import Kernel, OpDecl, launcher, register
from .dispatch import resolve

__all__ = ["splat", "OP", "PROB_EPS", "CPP_DTYPES", "TRITON_DTYPES"]

CPP_DTYPES = FLOATS
TRITON_DTYPES = (torch.float32,)
#: below this total probability a voxel gets uniform semantics (reference ``prob_sum > 1e-9``)
PROB_EPS = 1e-9
#: Gaussian-voxel pairs per chunk of the PyTorch path (about 100 bytes each at its peak)
_TORCH_CHUNK_PAIRS = 1 << 20
#: the C++ kernel's z lanes (``VW`` in ``csrc/splat_cpu.cpp``): its state rows are padded to a multiple
_CPP_LANES = 16


class _Grid(NamedTuple):
    shape: tuple[int, int, int]
    lower: tuple[float, float, float]
    voxel_size: float


def _state_shape(impl: str, n_ch: int, shape: list[int]) -> tuple[int, ...]:
    """The saved state of implementation ``impl`` (``vg3s_splat_state_numel`` for the C++ kernel)."""
    x, y, z = shape
    if impl == "cpp":
        return (x * (n_ch + 2) * y * (-(-z // _CPP_LANES) * _CPP_LANES),)
    return (x * y * z, n_ch + 2)


# --------------------------------------------------------------------------- C++ kernel
_HEAD = "int64_t J, int C, int X, int Y, int Z, const double* lower, double voxel, "
_C_FORWARD = CFunction("vg3s_splat_forward", _HEAD + "const T* means, const T* cinv, const T* w, const T* sem, "
                       "const int32_t* bounds, T* out, T* state, int nthreads", FLOATS)
_C_BACKWARD = CFunction("vg3s_splat_backward", _HEAD + "const T* means, const T* cinv, const T* w, const T* sem, "
                        "const int32_t* bounds, const T* state, const T* grad_out, T* g_means, T* g_cinv, T* g_w, "
                        "T* g_sem, int nthreads", FLOATS)
#: the C++ kernel's own count of its state's elements (``_state_shape`` must agree; tests/ops/test_splat.py)
C_STATE_NUMEL = CFunction("vg3s_splat_state_numel", "int C, int X, int Y, int Z", restype="int64_t")


def _cpp_call(fn: CFunction, who: str, means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor,
              shape: list[int], lower: list[float], voxel_size: float, **tensors: Tensor) -> None:
    x, y, z = shape
    call(fn, who, means.dtype, J=means.shape[0], C=sem.shape[1], X=x, Y=y, Z=z, lower=lower, voxel=float(voxel_size),
         means=means.contiguous(), cinv=cinv.contiguous(), w=weight.contiguous(), sem=sem.contiguous(),
         bounds=bounds.contiguous(), **tensors)


def _cpp_forward(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor, shape: list[int],
                 lower: list[float], voxel_size: float) -> tuple[Tensor, Tensor]:
    out = means.new_empty(*shape, sem.shape[1] + 1)
    state = means.new_empty(_state_shape("cpp", sem.shape[1], shape))
    _cpp_call(_C_FORWARD, "splat", means, cinv, weight, sem, bounds, shape, lower, voxel_size, out=out, state=state)
    return out, state


def _cpp_backward(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor, state: Tensor,
                  grad_out: Tensor, shape: list[int], lower: list[float],
                  voxel_size: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    grads = [t.new_empty(t.shape) for t in (means, cinv, weight, sem)]
    _cpp_call(_C_BACKWARD, "splat backward", means, cinv, weight, sem, bounds, shape, lower, voxel_size,
              state=state.contiguous(), grad_out=grad_out.to(means.dtype).contiguous(),
              **dict(zip(("g_means", "g_cinv", "g_w", "g_sem"), grads)))
    return tuple(grads)  # type: ignore[return-value]


# --------------------------------------------------------------------------- custom ops
def _forward_fake(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor, shape: list[int],
                  lower: list[float], voxel_size: float, impl: str) -> tuple[Tensor, Tensor]:
    impl = impl if means.device.type == "cpu" else "triton"  # what the device's kernel runs
    return means.new_empty(*shape, sem.shape[1] + 1), means.new_empty(_state_shape(impl, sem.shape[1], shape))


def _backward_fake(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, *rest: Any) -> tuple[Tensor, ...]:
    return tuple(t.new_empty(t.shape) for t in (means, cinv, weight, sem))


def _forward_setup(ctx, inputs: tuple, output: tuple[Tensor, Tensor]) -> None:
    *tensors, ctx.shape, ctx.lower, ctx.voxel_size, ctx.impl = inputs
    ctx.mark_non_differentiable(output[1])
    ctx.save_for_backward(*tensors, output[1])


def _forward_backward(ctx, grad_out: Tensor, grad_state: Tensor | None):
    grads = _backward_op(*ctx.saved_tensors, grad_out.contiguous(), ctx.shape, ctx.lower, ctx.voxel_size, ctx.impl)
    return *grads, None, None, None, None, None


_TENSORS = "Tensor means, Tensor cinv, Tensor weight, Tensor sem, Tensor bounds"
_GRID = "int[] shape, float[] lower, float voxel_size, str impl"
#: forward: ``means [J, 3]``, ``cinv [J, 6]``, ``weight [J]``, ``sem [J, C]`` (one float dtype), ``bounds
#: [J, 6]`` int32 -> ``(out [X, Y, Z, C + 1], state)``; backward: the gradients of ``out``
#: ``(g_means, g_cinv, g_weight, g_sem)``
_FORWARD = Kernel("splat_forward", f"({_TENSORS}, {_GRID}) -> (Tensor, Tensor)", _cpp_forward,
                  launcher("splat", "forward"), _forward_fake, _forward_setup, _forward_backward)
_BACKWARD = Kernel("splat_backward", f"({_TENSORS}, Tensor state, Tensor grad_out, {_GRID}) -> "
                   "(Tensor, Tensor, Tensor, Tensor)", _cpp_backward, launcher("splat", "backward"), _backward_fake)


# --------------------------------------------------------------------------- PyTorch reference
class _TorchSplat(torch.autograd.Function):
    """The chunked PyTorch path as one autograd node: the backward recomputes the pairs (memory-bounded)."""

    @staticmethod
    def forward(ctx, means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor, grid: _Grid) -> Tensor:
        out, state = _torch_forward(means, cinv, weight, sem, bounds, grid)
        ctx.save_for_backward(means, cinv, weight, sem, bounds, state)
        ctx.grid = grid
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        *args, state = ctx.saved_tensors
        return *_torch_backward(*args, state, grad_out, ctx.grid), None, None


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


def _pair_geometry(means: Tensor, cinv: Tensor, gi: Tensor, vox: Tensor, grid: _Grid):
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
                   grid: _Grid) -> tuple[Tensor, Tensor]:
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
                    grad_out: Tensor, grid: _Grid) -> tuple[Tensor, Tensor, Tensor, Tensor]:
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


# --------------------------------------------------------------------------- public entry point
def _reference(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor, shape: tuple[int, int, int],
               lower: tuple[float, float, float], voxel_size: float) -> Tensor:
    """The PyTorch path of :func:`splat` (any device and float dtype)."""
    grid = _Grid(tuple(int(v) for v in shape), tuple(float(v) for v in lower), float(voxel_size))
    return _TorchSplat.apply(*[t.contiguous() for t in (means, cinv, weight, sem, bounds)], grid)


OP = OpDecl("splat", "splat", _reference, CPP_DTYPES, TRITON_DTYPES, (_C_FORWARD, _C_BACKWARD, C_STATE_NUMEL),
            (_FORWARD, _BACKWARD))
_forward_op, _backward_op = register(OP)


def splat(means: Tensor, cinv: Tensor, weight: Tensor, sem: Tensor, bounds: Tensor, shape: tuple[int, int, int],
          lower: tuple[float, float, float], voxel_size: float) -> Tensor:
    """Splat one sample's Gaussians: ``[X, Y, Z, C + 1]`` probabilities (last channel = empty).

    Args:
        means: ``[J, 3]`` metres; cinv ``[J, 6]`` ``Sigma^-1`` entries ``(xx, yy, zz, xy, yz, xz)``; weight
            ``[J]`` ``(2 pi)^-3/2 sqrt(det Sigma^-1) * opacity``; sem ``[J, C]`` semantic probabilities; all
            one float dtype, differentiable.
        bounds: ``[J, 6]`` int32 half-open voxel boxes ``[x0, x1) x [y0, y1) x [z0, z1)``, clamped to the grid.
        shape, lower, voxel_size: the grid ``(X, Y, Z)``, its lower corner (metres) and the voxel edge.
    """
    impl = resolve(OP.title, means.device, means.dtype, OP.cpp_dtypes, OP.triton_dtypes)
    if impl == "torch":
        return OP.reference(means, cinv, weight, sem, bounds, shape, lower, voxel_size)
    args = [t.contiguous() for t in (means, cinv, weight, sem, bounds)]
    return _forward_op(*args, [int(v) for v in shape], [float(v) for v in lower], float(voxel_size), impl)[0]
