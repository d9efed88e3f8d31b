"""The on-disk token cache returns exactly what the VFM computes, shares entries, and stays bounded."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from vg3s.interfaces import VFM, ContractError, VFMTokens
from vg3s.vfm.token_cache import CachedVFM, TokenCache, vfm_fingerprint


class _Tiny(VFM):
    def __init__(self, seed: int = 0, frozen: bool = True) -> None:
        super().__init__(frozen=frozen, compute_dtype="float32")
        torch.manual_seed(seed)
        self.num_layers, self.token_dims, self.patch_size = 2, (8, 8), 4
        self.embed = nn.Conv2d(3, 8, 4, 4)
        self.calls = 0
        self.freeze_()

    def forward_tokens(self, images):
        self.calls += images.shape[0]
        b, _, s, _, h, w = images.shape
        x = self.embed(images[:, -1].flatten(0, 1)).flatten(2).transpose(1, 2).unflatten(0, (b, s))
        return VFMTokens([x, x.tanh()], [(h // 4, w // 4)] * 2, [4, 4], (h, w))


def test_hits_equal_fresh_tokens_and_skip_compute(tmp_path):
    vfm = _Tiny()
    cached = CachedVFM(vfm, TokenCache(tmp_path))
    images = torch.rand(3, 1, 2, 3, 8, 16)
    first = cached(images)
    assert vfm.calls == 3 and cached.cache.misses == 3
    again = cached(images[[2, 0]])
    assert vfm.calls == 3 and cached.cache.hits == 2  # served from disk
    ref = vfm(images[[2, 0]])
    for a, b in zip(again.layers, ref.layers):
        assert torch.equal(a, b)
    assert again.grids == first.grids and again.strides == [4, 4] and again.image_size == (8, 16)


def test_key_depends_on_weights_and_inputs(tmp_path):
    a, b = _Tiny(seed=0), _Tiny(seed=1)
    assert vfm_fingerprint(a) == vfm_fingerprint(_Tiny(seed=0)) != vfm_fingerprint(b)
    x = torch.rand(1, 2, 3, 8, 16)
    assert TokenCache.key("f", x) != TokenCache.key("f", x + 1e-3) != TokenCache.key("g", x)


def test_size_limit_evicts_least_recently_used(tmp_path):
    cache = TokenCache(tmp_path, max_bytes=3000)
    for i in range(5):
        cache.store(f"{i:02d}" + "0" * 62, [torch.zeros(200)], {"grids": [], "strides": [], "image_size": [1, 1]})
    assert cache.size() <= 3000
    assert cache.load("04" + "0" * 62) is not None and cache.load("00" + "0" * 62) is None


def test_corrupt_entry_is_a_miss(tmp_path):
    vfm = _Tiny()
    cached = CachedVFM(vfm, TokenCache(tmp_path))
    images = torch.rand(1, 1, 2, 3, 8, 16)
    cached(images)
    for p in tmp_path.glob("*/*.safetensors"):
        p.write_bytes(b"garbage")
    out = cached(images)
    assert vfm.calls == 2 and torch.equal(out.layers[0], vfm(images).layers[0])


def test_only_frozen_vfms_and_positive_limits():
    with pytest.raises(ContractError, match="frozen"):
        CachedVFM(_Tiny(frozen=False), TokenCache("/tmp/unused-vg3s-cache"))
    with pytest.raises(ContractError, match="max_gb"):
        TokenCache("/tmp/unused-vg3s-cache", max_bytes=0)
