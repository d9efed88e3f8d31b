"""On-disk cache of frozen-VFM tokens, shared by the jobs of a sweep.

Jobs of one sweep that use the same frozen VFM, weights and data (Table 3/4/5 vary only the
adapter) compute the same tokens for the same input. :class:`CachedVFM` wraps a frozen VFM and
keys each sample's tokens by

* a fingerprint of the VFM: its class, ``compute_dtype`` and a SHA-256 over every parameter and
  buffer (so a checkpoint, or the seed of a random initialisation, is part of the key), and
* a SHA-256 over the sample's transformed input images (which covers the sample, the resize /
  crop and the photometric distortion exactly: two jobs with the same seed see the same bytes),

and stores them as safetensors files, written atomically, so concurrent jobs can share one
directory. The cache is opt-in (``vfm_cache.enabled=true``) and keeps its size under
``max_bytes`` by evicting the least recently used files.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import Tensor

from vg3s.fileio import atomic_path
from vg3s.interfaces import VFM, ContractError, VFMSpec, VFMTokens

__all__ = ["vfm_fingerprint", "TokenCache", "CachedVFM"]


def vfm_fingerprint(vfm: VFM) -> str:
    """SHA-256 over the VFM's class, compute dtype and every parameter / buffer (hex, 16 chars)."""
    h = hashlib.sha256(f"{type(vfm).__module__}.{type(vfm).__qualname__}|{vfm.compute_dtype}".encode())
    for name, t in sorted(vfm.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


class TokenCache:
    """A directory of ``<key>.safetensors`` token files with an LRU size limit."""

    def __init__(self, root: str | Path, max_bytes: int = 4 << 30) -> None:
        if max_bytes <= 0:
            raise ContractError(f"vfm_cache.max_gb must be > 0, got {max_bytes / 2**30:g}")
        self.root = Path(root).expanduser()
        self.root.mkdir(parents=True, exist_ok=True)
        self.max_bytes = int(max_bytes)
        self.hits = self.misses = 0

    @staticmethod
    def key(fingerprint: str, images: Tensor) -> str:
        """Key of one sample: ``images [T, S, 3, H, W]`` as computed by the data pipeline."""
        h = hashlib.sha256(fingerprint.encode())
        h.update(str((tuple(images.shape), str(images.dtype))).encode())
        h.update(images.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
        return h.hexdigest()

    def _path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.safetensors"

    def load(self, key: str) -> tuple[list[Tensor], dict] | None:
        """``(layers, layout)`` or ``None`` when absent or unreadable (a corrupt file counts as a miss)."""
        path = self._path(key)
        try:
            with safe_open(str(path), framework="pt") as f:
                layout = json.loads(f.metadata()["layout"])
                layers = [f.get_tensor(f"layer{j}") for j in range(len(f.keys()))]
            os.utime(path)  # LRU: a hit counts as a use
        except Exception:  # noqa: BLE001 - a missing or corrupt file is a miss, recomputed and rewritten
            self.misses += 1
            return None
        self.hits += 1
        return layers, layout

    def store(self, key: str, layers: list[Tensor], layout: dict) -> None:
        path = self._path(key)
        path.parent.mkdir(exist_ok=True)
        with atomic_path(path) as tmp:
            save_file({f"layer{j}": x.contiguous() for j, x in enumerate(layers)}, str(tmp),
                      metadata={"layout": json.dumps(layout)})
        self.evict()

    def size(self) -> int:
        return sum(p.stat().st_size for p in self.root.glob("*/*.safetensors"))

    def evict(self) -> None:
        """Delete least recently used files until the cache fits ``max_bytes``."""
        files = []
        for p in self.root.glob("*/*.safetensors"):
            try:
                st = p.stat()
            except FileNotFoundError:  # removed by a concurrent job
                continue
            files.append((st.st_mtime, st.st_size, p))
        total = sum(s for _, s, _ in files)
        for _, s, p in sorted(files):
            if total <= self.max_bytes:
                break
            p.unlink(missing_ok=True)
            total -= s


class CachedVFM(VFM):
    """A frozen VFM whose per-sample tokens are read from / written to a :class:`TokenCache`.

    Behaves like the wrapped VFM (same contract, spec and state dict under ``vfm.``); only frozen
    VFMs can be cached, since trainable ones change their tokens at every step.
    """

    def __init__(self, vfm: VFM, cache: TokenCache) -> None:
        if not vfm.frozen:
            raise ContractError("vfm_cache.enabled=true needs a frozen VFM (vfm.frozen=true); a trainable VFM's "
                                "tokens change every step")
        super().__init__(frozen=True, compute_dtype=vfm.compute_dtype)
        self.vfm, self.cache = vfm, cache
        self.num_layers, self.token_dims, self.patch_size = vfm.num_layers, vfm.token_dims, vfm.patch_size
        self.default_width = vfm.default_width
        self.fingerprint = vfm_fingerprint(vfm)

    def spec(self, image_size: tuple[int, int]) -> VFMSpec:
        return self.vfm.spec(image_size)

    def forward(self, images: Tensor) -> VFMTokens:
        """``images [B, T, S, 3, H, W]`` -> tokens, computing only the samples not in the cache."""
        if images.dim() != 6:
            raise ContractError(f"CachedVFM expects images [B, T, S, 3, H, W], got {tuple(images.shape)}")
        self.vfm.check_image_size(images.shape[-2:])
        keys = [self.cache.key(self.fingerprint, images[b]) for b in range(images.shape[0])]
        found = [self.cache.load(k) for k in keys]
        missing = [b for b, f in enumerate(found) if f is None]
        if missing:
            fresh = self.vfm(images[missing])
            layout = {"grids": [list(g) for g in fresh.grids], "strides": list(fresh.strides),
                      "image_size": list(fresh.image_size)}
            for i, b in enumerate(missing):
                layers = [x[i] for x in fresh.layers]
                self.cache.store(keys[b], layers, layout)
                found[b] = (layers, layout)
        layout = found[0][1]
        layers = [torch.stack([f[0][j] for f in found]) for j in range(len(found[0][0]))]
        return VFMTokens(layers, [tuple(g) for g in layout["grids"]], list(layout["strides"]),
                         tuple(layout["image_size"]))
