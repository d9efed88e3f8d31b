"""A one-forward report of what a VFM returns (the ``probe`` CLI command prints it)."""

from __future__ import annotations

import resource
import sys
import time

import torch
from torch import Tensor

from vg3s.interfaces import VFM, VFMTokens

__all__ = ["probe_vfm"]


def _peak_rss_mib() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes on macOS, KiB on Linux


def _layer_rows(tokens: VFMTokens) -> list[str]:
    """One row per run of consecutive layers with the same shape, grid and stride."""
    rows: list[str] = []
    n = len(tokens.layers)
    start = 0
    for j in range(1, n + 1):
        same = j < n and (tuple(tokens.layers[j].shape), tokens.grids[j], tokens.strides[j]) == \
            (tuple(tokens.layers[start].shape), tokens.grids[start], tokens.strides[start])
        if same:
            continue
        x, (h, w), stride = tokens.layers[start], tokens.grids[start], tokens.strides[start]
        name = f"layer {start}" if j - 1 == start else f"layers {start}-{j - 1}"
        ok = "ok" if x.shape[2] == h * w else "MISMATCH"
        rows.append(f"  {name:<14} {list(x.shape)}  grid {h}x{w} (L = {h}*{w} = {h * w}, {ok})  "
                    f"stride {stride}  D = {x.shape[-1]}")
        start = j
    return rows


def probe_vfm(vfm: VFM, images: Tensor) -> str:
    """Run one forward of ``vfm`` on ``images [B, T, S, 3, H, W]`` and describe the tokens.

    The report names the VFM, its size and precision, the input, every layer's shape, grid
    (checked against ``L = h * w``) and stride, whether the result matches ``vfm.spec``, the
    wall time of the forward and the process's peak resident memory.
    """
    spec = vfm.spec(tuple(images.shape[-2:]))
    n_params = sum(p.numel() for p in vfm.parameters())
    dtypes = sorted({str(p.dtype).removeprefix("torch.") for p in vfm.parameters()})
    t0 = time.perf_counter()
    tokens = vfm(images)
    seconds = time.perf_counter() - t0
    b, t, s, _, hh, ww = images.shape
    out_mib = sum(x.numel() * x.element_size() for x in tokens.layers) / 2**20
    variant = getattr(vfm, "variant", None)
    name = type(vfm).__name__ + (f" ({variant})" if variant else "")
    matches = tokens.spec == spec
    lines = [
        f"{name}: {n_params / 1e6:.2f}M parameters ({', '.join(dtypes)}), frozen={vfm.frozen}, "
        f"compute_dtype={vfm.compute_dtype}, patch {vfm.patch_size}",
        f"input: images {list(images.shape)} (B={b}, T={t} frames, S={s} cameras, {hh}x{ww} px)",
        f"output: N = {len(tokens.layers)} layers, {out_mib:.1f} MiB ({tokens.layers[0].dtype}):",
        *_layer_rows(tokens),
        f"spec for {hh}x{ww}: {'matches' if matches else 'DOES NOT MATCH'} the returned tokens",
        f"forward: {seconds:.3f} s on {images.device} ({torch.get_num_threads()} threads); "
        f"process peak RSS {_peak_rss_mib():.0f} MiB",
    ]
    return "\n".join(lines)
