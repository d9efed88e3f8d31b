"""Exact farthest point sampling on CUDA (Triton): the picks of the reference loop, in one kernel launch.

Same contract as ``vg3s/ops/csrc/fps_cpu.cpp`` and the PyTorch loop of
:func:`vg3s.ops.fps.farthest_point_sampling`: sample ``b`` uses its first ``counts[b]`` points;
the first pick is point 0, each next pick the point with the largest squared distance to the chosen set,
the *first* such point on ties. The squared distance is ``fma(dz, dz, fma(dy, dy, dx * dx))`` (written
with ``tl.fma``: the rounding of the C++ kernel and of the PyTorch loop's ``sub / square_ / addcmul_``), so
the picks are the reference's, not merely as far.

Design: one program per sample walks all ``k`` picks in one launch (a pick depends on the previous one,
and a grid-wide barrier per pick would need co-resident programs, which Triton does not promise). Two
layouts, chosen by the launcher from the point count:

* *resident* (``N <= 8192``): the sample's coordinates and running distances live in registers for the
  whole kernel (up to 32 warps, 8 points per thread); a pick is one fused update + ``argmax`` (first index
  on ties) and three scalar loads of the new centre, with no other memory traffic;
* *blocked* (more points, e.g. the paper's ~37 k): the points are sorted along a Morton curve on the
  device (``argsort``, no host synchronisation) and cut into blocks of 512 with their bounding boxes; the
  running distances live in a ``[B, N]`` float32 scratch buffer (L2-resident). Per pick, a block is
  updated only when the new centre can come closer to its box than the block's largest distance -- an
  exact test: the box bound is computed with the same correctly rounded operations on smaller or equal
  magnitudes, so it never exceeds a computed point distance -- and the blocks to update go four at a time
  (one ``[4, 512]`` tile, independent loads). (An earlier CPU replay of the paper's case -- 37 k points, 19,200
  picks, blocks of 1024 -- updated 5-6 of the 37 blocks per pick on average.) Each block keeps its largest
  distance and the smallest *original* index holding it, so the pick is still the first index of the
  maximum.

No atomics, no host synchronisation. A sample runs on one SM: that is the price of exactness in one
launch (the picks are sequential); no GPU timing of it has been made here.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from torch import Tensor

from vg3s.interfaces import ContractError

from ._common import FP_FUSION, on_input_device, pow2, require

__all__ = ["forward", "RESIDENT_MAX"]

#: largest padded point count kept in registers (the resident layout)
RESIDENT_MAX = 8192
_BLOCK = 512  # points per block of the blocked layout
_ROUND = 4  # blocks updated together (one [R, BLOCK] tile: independent loads, one latency)


@triton.jit
def _sq_dist(x, y, z, cx, cy, cz):
    dx = x - cx
    dy = y - cy
    dz = z - cz
    return tl.fma(dz, dz, tl.fma(dy, dy, dx * dx))


@triton.jit
def _fps_resident_kernel(xyz_ptr, counts_ptr, out_ptr, N, K, BLOCK: tl.constexpr):
    b = tl.program_id(0).to(tl.int64)
    n = tl.load(counts_ptr + b)
    px = xyz_ptr + b * 3 * N
    py = px + N
    pz = py + N
    row = out_ptr + b * K
    tl.store(row, 0)
    lanes = tl.arange(0, BLOCK)
    real = lanes < n
    x = tl.load(px + lanes, mask=real, other=0.0)
    y = tl.load(py + lanes, mask=real, other=0.0)
    z = tl.load(pz + lanes, mask=real, other=0.0)
    # padding lanes at -inf never win: every real distance is >= 0
    dist = tl.where(real, float("inf"), float("-inf"))
    last = tl.zeros((), tl.int64)
    for i in range(1, K):
        dist = tl.minimum(dist, _sq_dist(x, y, z, tl.load(px + last), tl.load(py + last), tl.load(pz + last)))
        last = tl.argmax(dist, 0, tie_break_left=True).to(tl.int64)
        tl.store(row + i, last)


@triton.jit
def _fps_blocked_kernel(xyz_ptr, sorted_ptr, orig_ptr, counts_ptr, dist_ptr, out_ptr, N, NP, K,
                        BLOCK: tl.constexpr, NBP: tl.constexpr, R: tl.constexpr):
    b = tl.program_id(0).to(tl.int64)
    n = tl.load(counts_ptr + b)
    nb = (n + BLOCK - 1) // BLOCK
    px = xyz_ptr + b * 3 * N  # original order: the centre of a pick
    # spatially sorted, padded to whole blocks (NP): padding positions hold distance -inf, which no update
    # changes (min) and no pick selects, so the block tiles need no per-point mask and load vectorised
    sx = sorted_ptr + b * 3 * NP
    orig = orig_ptr + b * NP
    drow = dist_ptr + b * NP
    row = out_ptr + b * K
    lanes = tl.arange(0, BLOCK)
    blocks = tl.arange(0, NBP)
    big = N  # an index past every point
    # per block: bounding box, largest running distance and the first (original) index holding it
    lo_x = tl.zeros((NBP,), tl.float32)
    lo_y = tl.zeros((NBP,), tl.float32)
    lo_z = tl.zeros((NBP,), tl.float32)
    hi_x = tl.zeros((NBP,), tl.float32)
    hi_y = tl.zeros((NBP,), tl.float32)
    hi_z = tl.zeros((NBP,), tl.float32)
    first = tl.full((NBP,), big, tl.int64)
    for j in range(0, nb):
        offs = j * BLOCK + lanes
        real = offs < n
        tl.store(drow + offs, tl.where(real, float("inf"), float("-inf")))
        at = blocks == j
        x = tl.load(sx + offs)
        y = tl.load(sx + NP + offs)
        z = tl.load(sx + 2 * NP + offs)
        lo_x = tl.where(at, tl.min(tl.where(real, x, float("inf")), 0), lo_x)
        lo_y = tl.where(at, tl.min(tl.where(real, y, float("inf")), 0), lo_y)
        lo_z = tl.where(at, tl.min(tl.where(real, z, float("inf")), 0), lo_z)
        hi_x = tl.where(at, tl.max(tl.where(real, x, float("-inf")), 0), hi_x)
        hi_y = tl.where(at, tl.max(tl.where(real, y, float("-inf")), 0), hi_y)
        hi_z = tl.where(at, tl.max(tl.where(real, z, float("-inf")), 0), hi_z)
        first = tl.where(at, tl.min(tl.load(orig + offs, mask=real, other=big), 0), first)
    live = blocks < nb
    peak = tl.where(live, float("inf"), float("-inf"))
    rounds = tl.arange(0, R)
    tl.store(row, 0)
    last = tl.zeros((), tl.int64)
    for i in range(1, K):
        cx = tl.load(px + last)
        cy = tl.load(px + N + last)
        cz = tl.load(px + 2 * N + last)
        # a lower bound of the new distance over each block's box, rounded as the distances are: the same
        # correctly rounded ops on smaller (or equal) magnitudes, so no point of a block can come out below it.
        # A block whose bound is >= its largest distance keeps all its distances: it is skipped, exactly.
        gx = tl.where(cx < lo_x, lo_x - cx, tl.where(cx > hi_x, cx - hi_x, 0.0))
        gy = tl.where(cy < lo_y, lo_y - cy, tl.where(cy > hi_y, cy - hi_y, 0.0))
        gz = tl.where(cz < lo_z, lo_z - cz, tl.where(cz > hi_z, cz - hi_z, 0.0))
        todo = (live & (tl.fma(gz, gz, tl.fma(gy, gy, gx * gx)) < peak)).to(tl.int32)
        rank = tl.cumsum(todo, 0)  # 1, 2, ... along the blocks to update
        for q in range(0, tl.sum(todo, 0), R):
            # this round's R blocks (ranks q + 1 .. q + R) as an [R, NBP] one-hot selection; -1 past the last
            sel = (todo[None, :] > 0) & (rank[None, :] == (q + 1 + rounds)[:, None])
            picked = tl.max(tl.where(sel, blocks[None, :], -1), 1)  # [R]
            offs = picked.to(tl.int64)[:, None] * BLOCK + lanes[None, :]  # [R, BLOCK]
            real = tl.broadcast_to((picked >= 0)[:, None], (R, BLOCK))
            d = tl.load(drow + offs, mask=real, other=float("-inf"))
            d = tl.minimum(d, _sq_dist(tl.load(sx + offs, mask=real, other=0.0),
                                       tl.load(sx + NP + offs, mask=real, other=0.0),
                                       tl.load(sx + 2 * NP + offs, mask=real, other=0.0), cx, cy, cz))
            tl.store(drow + offs, d, mask=real)
            block_peak = tl.max(d, 1)  # [R]
            block_first = tl.min(tl.where(d == block_peak[:, None], tl.load(orig + offs, mask=real, other=big), big), 1)
            hit = tl.max(sel.to(tl.int32), 0) > 0
            peak = tl.where(hit, tl.max(tl.where(sel, block_peak[:, None], float("-inf")), 0), peak)
            first = tl.where(hit, tl.min(tl.where(sel, block_first[:, None], big), 0), first)
        # the first original index among the blocks holding the largest distance
        last = tl.min(tl.where(peak == tl.max(peak, 0), first, big), 0)
        tl.store(row + i, last)


def _spread10(v: Tensor) -> Tensor:
    """The 10 low bits of ``v`` spread to every third bit (one axis of a 30-bit Morton code)."""
    v = v & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    return (v | (v << 2)) & 0x09249249


def _morton_order(points: Tensor, counts: Tensor) -> Tensor:
    """``[B, N]`` positions that sort each sample's real points along a Morton curve (padding last), so a
    block of consecutive sorted points is spatially compact. Device tensor ops only."""
    b, n, _ = points.shape
    real = torch.arange(n, device=points.device)[None] < counts[:, None]  # [B, N]
    lo = torch.where(real[..., None], points, float("inf")).amin(1, keepdim=True)
    hi = torch.where(real[..., None], points, float("-inf")).amax(1, keepdim=True)
    q = ((points - lo) / (hi - lo).clamp(min=1e-30) * 1023.0).clamp(0, 1023).long()
    key = _spread10(q[..., 0]) | (_spread10(q[..., 1]) << 1) | (_spread10(q[..., 2]) << 2)
    return torch.argsort(torch.where(real, key, 1 << 31), dim=1, stable=True)


@on_input_device
def forward(points: Tensor, counts: Tensor, k: int, block: int | None = None) -> Tensor:
    """Farthest point sampling of every sample: indices ``[B, k]`` (int64) into ``points``.

    Args:
        points: ``[B, N, 3]`` float32, finite (the caller checks; see
            :func:`~vg3s.ops.fps.farthest_point_sampling`).
        counts: ``[B]`` integer, ``1 <= counts[b]`` (the caller checks: that needs a host sync); values are
            clamped to ``[1, N]``, so a bad count never reads out of bounds. Sample ``b`` uses its first
            ``counts[b]`` points.
        k: picks per sample (``>= 0``); past ``counts[b]`` picks a sample repeats chosen points.
        block: points per block of the blocked layout (a power of two); ``None`` picks the layout from
            ``N`` (resident up to :data:`RESIDENT_MAX` points, else blocks of 512). Tests pass a small
            block to exercise the blocked layout at small sizes.
    """
    require("triton fps", "points", points, (torch.float32,), ndim=3)
    require("triton fps", "counts", counts, (torch.int64, torch.int32), ndim=1, device=points.device)
    b, n, three = points.shape
    if three != 3 or counts.shape[0] != b:
        raise ContractError(f"triton fps: points must be [B, N, 3] and counts [B], got {tuple(points.shape)} "
                            f"and {tuple(counts.shape)}")
    if k < 0:
        raise ContractError(f"triton fps: k must be >= 0, got {k}")
    if block is not None and (block < 16 or block & (block - 1)):
        raise ContractError(f"triton fps: block must be a power of two >= 16, got {block}")
    out = torch.empty(b, k, dtype=torch.int64, device=points.device)
    if k == 0 or b == 0:
        return out
    if n == 0:
        raise ContractError("triton fps: every sample needs >= 1 point, got N = 0")
    points = points.contiguous()
    xyz = points.transpose(1, 2).contiguous()  # [B, 3, N]
    cnt = counts.to(torch.int64).clamp(1, n).contiguous()
    if block is None and pow2(n) <= RESIDENT_MAX:
        block = pow2(n, 16)
        _fps_resident_kernel[(b,)](xyz, cnt, out, n, k, BLOCK=block, num_warps=max(1, min(32, block // 256)),
                                   enable_fp_fusion=FP_FUSION)
        return out
    block = block or _BLOCK
    padded = triton.cdiv(n, block) * block
    order = _morton_order(points, cnt)
    spatial = xyz.new_zeros(b, 3, padded)
    spatial[..., :n] = torch.gather(xyz, 2, order[:, None].expand(b, 3, n))
    orig = order.new_full((b, padded), n)
    orig[:, :n] = order
    dist = torch.empty(b, padded, dtype=torch.float32, device=points.device)
    _fps_blocked_kernel[(b,)](xyz, spatial, orig, cnt, dist, out, n, padded, k, BLOCK=block,
                              NBP=pow2(triton.cdiv(n, block)), R=_ROUND,
                              num_warps=max(1, min(8, block * _ROUND // 256)), enable_fp_fusion=FP_FUSION)
    return out
