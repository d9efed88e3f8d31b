"""The inputs of the self-supervised objectives: DINOv2's multi-crop (geometric and photometric augmentation) and
iBOT's block masks (the sources and the probabilities: :mod:`vg3s.vfm.pretrain.ssl`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from vg3s.vfm.pretrain.recipe import SSLRecipe

__all__ = ["block_masks", "multi_crop"]

_BLUR_P = (0.0, 0.9, 0.5)  # effective blur probability of global 1, global 2, local crops (see module doc)
_SOLARIZE_P = 0.2  # global 2 only



def block_masks(n_images: int, grid: int, rng: np.random.Generator, recipe: SSLRecipe) -> Tensor:
    """iBOT masks ``[n_images, grid * grid]`` bool for the global crops of a batch.

    ``int(n_images * mask_probability)`` images (a random subset) get a mask with stratified ratios: edges
    ``linspace(lo, hi, n_m + 1)``, DINOv2 draws ``r_i ~ U[edge_i, edge_i+1]`` and masks what its block generator
    reaches of ``int(N r_i)`` cells; DINOv3 targets ``int(N edge_i+1)`` and tops up with random cells.
    Blocks: area ``U[4, min(remaining, N / 2)]``, aspect log-uniform in ``[0.3, 1 / 0.3]``, strictly inside the
    grid, kept when they add ``1..remaining`` new cells, 10 tries per block.
    """
    n = grid * grid
    masks = np.zeros((n_images, grid, grid), dtype=bool)
    n_m = int(n_images * recipe.mask_probability)
    edges = np.linspace(recipe.mask_ratio[0], recipe.mask_ratio[1], n_m + 1)
    chosen = rng.permutation(n_images)[:n_m]
    for i, img in enumerate(chosen):
        ratio = edges[i + 1] if recipe.mask_upper_edge else rng.uniform(edges[i], edges[i + 1])
        target = int(n * ratio)
        m = masks[img]
        while m.sum() < target:
            remaining = target - int(m.sum())
            added = False
            for _ in range(10):
                area = rng.uniform(4, max(4.0, min(remaining, n / 2)))
                aspect = math.exp(rng.uniform(math.log(0.3), math.log(1 / 0.3)))
                h, w = round(math.sqrt(area * aspect)), round(math.sqrt(area / aspect))
                if not (0 < h < grid and 0 < w < grid):
                    continue
                top, left = rng.integers(0, grid - h + 1), rng.integers(0, grid - w + 1)
                new = int((~m[top:top + h, left:left + w]).sum())
                if 0 < new <= remaining:
                    m[top:top + h, left:left + w] = True
                    added = True
                    break
            if not added:
                break
        if recipe.mask_upper_edge and m.sum() < target:
            free = np.flatnonzero(~m.reshape(-1))
            m.reshape(-1)[rng.choice(free, target - int(m.sum()), replace=False)] = True
    return torch.from_numpy(masks.reshape(n_images, n))


def _crop_box(h: int, w: int, scale: tuple[float, float], rng: np.random.Generator) -> tuple[int, int, int, int]:
    """torchvision's RandomResizedCrop box ``(top, left, height, width)``: area share in ``scale``, aspect
    log-uniform in ``[3/4, 4/3]``, 10 tries, else the central crop."""
    for _ in range(10):
        area = h * w * rng.uniform(*scale)
        aspect = math.exp(rng.uniform(math.log(3 / 4), math.log(4 / 3)))
        cw, ch = round(math.sqrt(area * aspect)), round(math.sqrt(area / aspect))
        if 0 < cw <= w and 0 < ch <= h:
            return int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1)), ch, cw
    side = min(h, w)
    return (h - side) // 2, (w - side) // 2, side, side


def _gray(x: Tensor) -> Tensor:
    return (0.299 * x[0] + 0.587 * x[1] + 0.114 * x[2])[None]


def _colour(x: Tensor, rng: np.random.Generator, blur_p: float, solarize_p: float) -> Tensor:
    """DINOv2's photometric pipeline on one crop ``[3, h, w]`` in [0, 1]."""
    if rng.random() < 0.8:  # ColorJitter(0.4, 0.4, 0.2, 0.1), in a fixed order
        x = x * rng.uniform(0.6, 1.4)
        x = (x - _gray(x).mean()) * rng.uniform(0.6, 1.4) + _gray(x).mean()
        x = (x - _gray(x)) * rng.uniform(0.8, 1.2) + _gray(x)
        # hue: a rotation of the chroma plane (YIQ), +-0.1 of a turn
        a = 2 * math.pi * rng.uniform(-0.1, 0.1)
        yiq = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
        rot = torch.tensor([[1.0, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        x = torch.einsum("ij,jhw->ihw", torch.linalg.inv(yiq) @ rot @ yiq, x).clamp(0, 1)
    if rng.random() < 0.2:
        x = _gray(x).expand(3, -1, -1)
    if rng.random() < blur_p:
        sigma = rng.uniform(0.1, 2.0)
        k = torch.exp(-0.5 * (torch.arange(9.0) - 4) ** 2 / sigma**2)
        k = (k / k.sum()).to(x.dtype)
        pad = F.pad(x[None], (4, 4, 4, 4), mode="reflect")
        x = F.conv2d(F.conv2d(pad, k.view(1, 1, 1, 9).expand(3, 1, 1, 9), groups=3),
                     k.view(1, 1, 9, 1).expand(3, 1, 9, 1), groups=3)[0]
    if rng.random() < solarize_p:
        x = torch.where(x >= 0.5, 1.0 - x, x)
    return x.clamp(0, 1)


def _resize(x: Tensor, box: tuple[int, int, int, int], size: int, flip: bool) -> Tensor:
    top, left, h, w = box
    y = F.interpolate(x[None, :, top:top + h, left:left + w], size=(size, size), mode="bicubic", antialias=True,
                      align_corners=False)[0].clamp(0, 1)
    return y.flip(-1) if flip else y


def multi_crop(images: Tensor, patch: int, recipe: SSLRecipe, rng: np.random.Generator, gram: bool
               ) -> dict[str, Any]:
    """The crops of ``images [N, 3, H, W]`` in [0, 1].

    Returns ``global [2][N, 3, g, g]``, ``local [n_l][N, 3, l, l]`` and, with ``gram``, ``gram [2][N, 3, u g, u g]``
    (the global crops' boxes and flips without photometric distortion, at ``gram_upscale`` times the size).
    """
    g, loc = recipe.global_patches * patch, recipe.local_patches * patch
    out: dict[str, Any] = {"global": [[], []], "local": [[] for _ in range(recipe.local_crops)], "gram": [[], []]}
    for x in images:
        h, w = x.shape[-2:]
        for c in range(2):
            box, flip = _crop_box(h, w, recipe.global_scale, rng), bool(rng.random() < 0.5)
            crop = _resize(x, box, g, flip)
            out["global"][c].append(_colour(crop, rng, _BLUR_P[c], _SOLARIZE_P if c == 1 else 0.0))
            if gram:
                out["gram"][c].append(_resize(x, box, recipe.gram_upscale * g, flip))
        for c in range(recipe.local_crops):
            box, flip = _crop_box(h, w, recipe.local_scale, rng), bool(rng.random() < 0.5)
            out["local"][c].append(_colour(_resize(x, box, loc, flip), rng, _BLUR_P[2], 0.0))
    return {k: [torch.stack(v) for v in views] if views and views[0] else None for k, views in out.items()}
