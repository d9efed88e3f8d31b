"""Multi-level deformable sampling of (key point, camera) pairs: the custom op ``vg3s::deform_sample``.

For pair ``i`` of ``n`` with image ``img[i] = b * S + s``, output row ``gid[i] = b * A + a``, normalised
coordinates ``uv[i]`` (``u`` along the width) and attention weights ``w[i, l, g]``::

    out[gid[i], g * Dg + c] += sum_l w[i, l, g] * bilinear(level_l[img[i]], u w_l - 0.5, v h_l - 0.5)[g * Dg + c]

with corners outside the map reading 0: ``F.grid_sample(bilinear, zeros padding, align_corners=False)`` at
``2 uv - 1``, which is what the reference CUDA op (``DeformableAggregationFunction``) computes. Gradients
reach the maps, the weights and ``uv``.

Dispatch (:mod:`vg3s.ops.dispatch`): ``csrc/deform_cpu.cpp`` for float32 / float64 CPU tensors with at most
64 attention groups, :mod:`vg3s.ops.triton.deform` for float32 CUDA tensors (both fused over levels and
taps, no ``[pairs, D]`` buffer, channels-last maps), else the PyTorch reference: one ``grid_sample`` per
level over all cameras at once, the camera images stacked along the height with one zero row between
them (so a tap up to a pixel past an image's edge reads zero, as the padding would; farther taps are
masked), then a weighted ``index_add_``. It needs no host synchronisation.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from .abi import FLOATS, CFunction, call
from .decl import Kernel, OpDecl, launcher, register
from .dispatch import resolve

__all__ = ["SamplingLevels", "deformable_sample", "OP", "CPP_DTYPES", "TRITON_DTYPES", "CPP_MAX_GROUPS"]

CPP_DTYPES = FLOATS
TRITON_DTYPES = (torch.float32,)
#: attention groups the C++ kernel takes (its per-tap scratch size)
CPP_MAX_GROUPS = 64
_LAYOUTS = ("channels_last", "stacked")


class SamplingLevels(list):
    """The pyramid levels ``[B, S, D, h, w]`` (a plain list of them) plus the copies the samplers read.

    Every path reads converted maps: float32 (the levels are bf16 under autocast), channels-last
    ``[B * S, h, w, D]`` for the native kernels (a transpose of every level), camera-stacked
    ``[1, D, B * S * (h + 1), w]`` for the PyTorch path. The decoder's blocks all sample the same pyramid, so
    the decoder wraps it once per forward and :func:`deformable_sample` converts each (dtype, layout) once
    and reuses it: at the paper size the cast and transpose cost ~0.16 s per block forward and as much again
    in backward, and one shared copy stands in for one saved per block. Gradients of all blocks accumulate
    on the shared copy and flow back through one conversion.
    """

    def __init__(self, levels: list[Tensor]) -> None:
        super().__init__(levels)
        self._converted: dict[tuple[torch.dtype, str], list[Tensor]] = {}

    def converted(self, dtype: torch.dtype, layout: str) -> list[Tensor]:
        """The levels as ``dtype`` in ``layout`` (``"channels_last"`` or ``"stacked"``), made on first use."""
        key = (dtype, layout)
        if key not in self._converted:
            self._converted[key] = _convert(self, dtype, layout)
        return self._converted[key]


def _convert(levels: list[Tensor], dtype: torch.dtype, layout: str) -> list[Tensor]:
    if layout not in _LAYOUTS:
        raise ValueError(f"layout must be one of {_LAYOUTS}, got {layout!r}")
    if layout == "channels_last":  # a tap reads D contiguous values
        return [x.to(dtype).permute(0, 1, 3, 4, 2).flatten(0, 1).contiguous() for x in levels]
    out = []
    for x in levels:
        b, s, d, h, w = x.shape
        padded = F.pad(x.to(dtype).flatten(0, 1), (0, 0, 0, 1))  # [B * S, D, h + 1, w]: a zero row below each
        out.append(padded.transpose(0, 1).reshape(1, d, b * s * (h + 1), w))
    return out


def _maps(levels: list[Tensor], dtype: torch.dtype, layout: str) -> list[Tensor]:
    if isinstance(levels, SamplingLevels):
        return levels.converted(dtype, layout)
    return _convert(levels, dtype, layout)


_HEAD = "int64_t n, int L, int G, int D, int64_t rows, int64_t images, const int64_t* hw, const T* const* maps, "
_C_FORWARD = CFunction("vg3s_deform_forward", _HEAD + "const int64_t* img, const int64_t* gid, const T* uv, "
                       "const T* w, T* out, int nthreads", FLOATS)
_C_BACKWARD = CFunction("vg3s_deform_backward", _HEAD + "const int64_t* img, const int64_t* gid, const T* uv, "
                        "const T* w, const T* grad_out, T* const* g_maps, T* g_uv, T* g_w, int nthreads", FLOATS)


def _cpp_call(fn: CFunction, who: str, img: Tensor, gid: Tensor, rows: int, uv: Tensor, weights: Tensor,
              maps: list[Tensor], **tensors: Any) -> None:
    n, num_levels, g = weights.shape
    maps = [m.contiguous() for m in maps]
    call(fn, who, uv.dtype, n=n, L=num_levels, G=g, D=maps[0].shape[-1], rows=rows, images=maps[0].shape[0],
         hw=torch.tensor([m.shape[1:3] for m in maps], dtype=torch.int64), maps=maps, img=img.contiguous(),
         gid=gid.contiguous(), uv=uv.contiguous(), w=weights.contiguous(), **tensors)


def _cpp_forward(img: Tensor, gid: Tensor, rows: int, uv: Tensor, weights: Tensor, maps: list[Tensor]) -> Tensor:
    out = uv.new_empty(rows, maps[0].shape[-1])
    _cpp_call(_C_FORWARD, "deformable sampling", img, gid, rows, uv, weights, maps, out=out)
    return out


def _cpp_backward(img: Tensor, gid: Tensor, uv: Tensor, weights: Tensor, maps: list[Tensor],
                  grad_out: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    g_flat = maps[0].new_zeros(sum(m.numel() for m in maps))
    g_uv, g_w = uv.new_empty(uv.shape), weights.new_empty(weights.shape)
    _cpp_call(_C_BACKWARD, "deformable sampling backward", img, gid, grad_out.shape[0], uv, weights, maps,
              grad_out=grad_out.to(uv.dtype).contiguous(), g_maps=_split(g_flat, maps), g_uv=g_uv, g_w=g_w)
    return g_uv, g_w, g_flat


def _sample_fake(img: Tensor, gid: Tensor, rows: int, uv: Tensor, weights: Tensor, maps: list[Tensor],
                 impl: str) -> Tensor:
    return uv.new_empty(rows, maps[0].shape[-1])


def _sample_backward_fake(img: Tensor, gid: Tensor, uv: Tensor, weights: Tensor, maps: list[Tensor],
                          grad_out: Tensor, impl: str) -> tuple[Tensor, Tensor, Tensor]:
    return uv.new_empty(uv.shape), weights.new_empty(weights.shape), maps[0].new_empty(sum(m.numel() for m in maps))


def _split(flat: Tensor, maps: list[Tensor]) -> list[Tensor]:
    """The per-level views of a flat buffer of the maps' gradients."""
    return [part.view(m.shape) for part, m in zip(flat.split([m.numel() for m in maps]), maps)]


def _sample_setup(ctx, inputs: tuple, output: Tensor) -> None:
    img, gid, _, uv, weights, maps, ctx.impl = inputs
    ctx.save_for_backward(img, gid, uv, weights, *maps)


def _sample_backward(ctx, grad: Tensor):
    img, gid, uv, weights, *maps = ctx.saved_tensors
    g_uv, g_w, g_flat = _sample_backward_op(img, gid, uv, weights, maps, grad.contiguous(), ctx.impl)
    return None, None, None, g_uv, g_w, _split(g_flat, maps), None


#: forward: ``img / gid [n]`` int64, ``uv [n, 2]``, ``weights [n, L, G]``, ``L`` channels-last maps
#: ``[B * S, h, w, D]`` of one float dtype -> ``[rows, D]``; backward: ``(g_uv [n, 2], g_weights [n, L, G],
#: g_flat)``, ``g_flat`` the map gradients one after the other (custom-op outputs may not alias each other)
_FORWARD = Kernel("deform_sample", "(Tensor img, Tensor gid, int rows, Tensor uv, Tensor weights, Tensor[] maps, "
                  "str impl) -> Tensor", _cpp_forward, launcher("deform", "forward"), _sample_fake, _sample_setup,
                  _sample_backward)
_BACKWARD = Kernel("deform_sample_backward", "(Tensor img, Tensor gid, Tensor uv, Tensor weights, Tensor[] maps, "
                   "Tensor grad_out, str impl) -> (Tensor, Tensor, Tensor)", _cpp_backward,
                   launcher("deform", "backward_flat"), _sample_backward_fake)


def _reference(levels: list[Tensor], img: Tensor, gid: Tensor, rows: int, uv: Tensor, weights: Tensor) -> Tensor:
    """The PyTorch path of :func:`deformable_sample` (any device and float dtype; ``n > 0`` pairs)."""
    n, _, g = weights.shape
    d = levels[0].shape[2]
    images = levels[0].shape[0] * levels[0].shape[1]
    u = 2 * uv[:, 0] - 1
    total = 0
    for lvl, stacked in enumerate(_maps(levels, uv.dtype, "stacked")):  # [1, D, B * S * (h + 1), w]
        h = stacked.shape[2] // images - 1
        # row (h + 1) * img + v h - 0.5 of the stacked map, in grid_sample's [-1, 1] convention
        v = 2 * ((h + 1) * img.to(uv.dtype) + h * uv[:, 1]) / stacked.shape[2] - 1
        grid = torch.stack([u, v], dim=-1).view(1, n, 1, 2)
        sampled = F.grid_sample(stacked, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        # a tap more than a pixel above / below its image would read the neighbouring image: it reads 0 instead
        y = h * uv[:, 1] - 0.5
        w = weights[:, lvl] * ((y >= -1) & (y < h)).to(weights.dtype)[:, None]
        total = total + (sampled[0, :, :, 0].t().reshape(n, g, d // g) * w[..., None]).reshape(n, d)
    return uv.new_zeros(rows, d).index_add_(0, gid, total)


OP = OpDecl("deform", "deformable sampling", _reference, CPP_DTYPES, TRITON_DTYPES, (_C_FORWARD, _C_BACKWARD),
            (_FORWARD, _BACKWARD))
_sample_op, _sample_backward_op = register(OP)


def deformable_sample(levels: list[Tensor], img: Tensor, gid: Tensor, rows: int, uv: Tensor,
                      weights: Tensor) -> Tensor:
    """Weighted multi-level bilinear sampling of ``n`` pairs, summed per output row: ``[rows, D]``.

    Args:
        levels: ``L`` maps ``[B, S, D, h_l, w_l]`` (any float dtype, converted to ``uv``'s); a
            :class:`SamplingLevels` converts them once for all calls.
        img: ``[n]`` int64 image ``b * S + s`` of each pair; gid ``[n]`` int64 output row (``< rows``); both
            trusted to be in range (checking would cost a host synchronisation).
        uv: ``[n, 2]`` normalised coordinates; weights ``[n, L, G]`` (``G`` divides ``D``).
    """
    n, _, g = weights.shape
    d = levels[0].shape[2]
    if n == 0:
        return uv.new_zeros(rows, d)
    limit = f"the C++ kernel takes at most {CPP_MAX_GROUPS} attention groups, got {g}" if g > CPP_MAX_GROUPS else ""
    impl = resolve(OP.title, uv.device, uv.dtype, OP.cpp_dtypes, OP.triton_dtypes, cpp_limit=limit)
    if impl == "torch":
        return OP.reference(levels, img, gid, rows, uv, weights)
    maps = _maps(levels, uv.dtype, "channels_last")  # float32 even under autocast
    return _sample_op(img, gid, rows, uv.contiguous(), weights.to(uv.dtype).contiguous(), maps, impl)
