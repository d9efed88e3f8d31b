"""Exact farthest point sampling: the custom op ``vg3s::fps`` (C++ on CPU, Triton on CUDA) and its reference.

Sample ``b`` of ``points [B, N, 3]`` uses its first ``counts[b] >= 1`` points (the rest is padding, never
picked). It starts from point 0 and then repeatedly takes the point farthest from the chosen set (the
first one on ties), as ``pointops.farthest_point_sampling``; once a sample's points are exhausted its
further picks repeat chosen points. Every path computes the squared distance with the rounding of the
reference loop below (``sub``, ``square_``, ``addcmul_``: ``fma(dz, dz, fma(dy, dy, dx * dx))`` on an FMA
CPU), so all of them make the same picks, not merely equally far ones.

Dispatch (:mod:`vg3s.ops.dispatch`): the points are converted to float32 first (the picks are indices,
not differentiable), so every float dtype takes the native kernel: ``csrc/fps_cpu.cpp`` on CPU (one C++
loop instead of ~8 small tensor ops per pick), :mod:`vg3s.ops.triton.fps` on CUDA (one launch for all
picks); the PyTorch loop otherwise or with ``kernels.backend=torch``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import checks
from .abi import CFunction, call
from .decl import Kernel, OpDecl, launcher, register
from .dispatch import resolve

__all__ = ["farthest_point_sampling", "OP"]

_DTYPES = (torch.float32,)


_C_FPS = CFunction("vg3s_fps", "int64_t B, int64_t N, int64_t k, const float* points, const int64_t* counts, "
                   "int64_t* out, int nthreads")


def _cpp(points: Tensor, counts: Tensor, k: int) -> Tensor:
    b, n, _ = points.shape
    idx = torch.empty(b, k, dtype=torch.int64)
    call(_C_FPS, "farthest_point_sampling", B=b, N=n, k=k, points=points.contiguous(), counts=counts.contiguous(),
         out=idx)
    return idx


def _fps_fake(points: Tensor, counts: Tensor, k: int, impl: str) -> Tensor:
    return points.new_empty((points.shape[0], k), dtype=torch.int64)


#: ``points [B, N, 3]`` float32, ``counts [B]`` int64 in ``[1, N]`` -> picks ``[B, k]`` int64 (no gradient)
_KERNEL = Kernel("fps", "(Tensor points, Tensor counts, int k, str impl) -> Tensor", _cpp, launcher("fps", "forward"),
                 _fps_fake)


def farthest_point_sampling(points: Tensor, counts: Tensor, k: int) -> Tensor:
    """Farthest point sampling of every sample: ``points [B, N, 3]``, ``counts [B]`` -> indices ``[B, k]`` int64.

    ``counts < 1`` and non-finite points raise a :class:`ValueError` when :mod:`vg3s.ops.checks` runs (the
    check costs a host synchronisation on CUDA); otherwise ``counts`` is clamped to ``[1, N]``.
    """
    b, n, _ = points.shape
    if k < 0:
        raise ValueError(f"farthest_point_sampling needs k >= 0 picks, got {k}")
    if checks.enabled():
        if bool((counts < 1).any()):
            raise ValueError(f"farthest_point_sampling needs >= 1 point per sample, got counts {counts.tolist()}")
        if not bool(torch.isfinite(points).all()):
            raise ValueError("farthest_point_sampling got NaN/inf point coordinates; drop non-finite points first")
    if k == 0 or b == 0:
        return torch.zeros(b, 0, dtype=torch.int64, device=points.device)
    pts = points.detach().float()
    cnt = counts.to(device=points.device, dtype=torch.int64).clamp(1, n)
    impl = resolve(OP.title, points.device, pts.dtype, OP.cpp_dtypes, OP.triton_dtypes)
    if impl != "torch":
        return _fps_op(pts, cnt, k, impl)
    return OP.reference(pts, cnt, k)


def _reference(points: Tensor, counts: Tensor, k: int) -> Tensor:
    """The PyTorch loop: one pass over the points per pick, all samples at once (any device)."""
    b, n, _ = points.shape
    p = points.transpose(1, 2).contiguous()  # [B, 3, N]
    x, y, z = p.unbind(1)
    dist = torch.full((b, n), float("inf"), device=points.device)
    dist[torch.arange(n, device=points.device)[None] >= counts[:, None]] = -1.0
    idx = torch.zeros(b, k, dtype=torch.long, device=points.device)
    last = torch.zeros(b, 1, dtype=torch.long, device=points.device)
    buf, tmp = torch.empty_like(dist), torch.empty_like(dist)
    for i in range(1, k):
        c = torch.gather(p, 2, last[:, None].expand(b, 3, 1))[..., 0]  # [B, 3]
        torch.sub(x, c[:, :1], out=buf).square_()
        buf.addcmul_(torch.sub(y, c[:, 1:2], out=tmp), tmp)
        buf.addcmul_(torch.sub(z, c[:, 2:], out=tmp), tmp)
        torch.minimum(dist, buf, out=dist)
        last = dist.argmax(1, keepdim=True)
        idx[:, i] = last[:, 0]
    return idx


OP = OpDecl("fps", "farthest_point_sampling", _reference, _DTYPES, _DTYPES, (_C_FPS,), (_KERNEL,))
(_fps_op,) = register(OP)
