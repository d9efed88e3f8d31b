"""``vfm_cache.enabled=true``: a second job with the same frozen VFM reads its tokens from disk."""

from __future__ import annotations

import json

from vg3s.engine.app import run_task


def test_second_run_reuses_cached_tokens_and_matches(tiny_cfg, tmp_path):
    cache = tmp_path / "tokens"
    common = ("train.max_steps=4", "vfm_cache.enabled=true", f"vfm_cache.dir={cache}", "train.eval_every=100")
    run_task(tiny_cfg(*common, run="a"))
    files = sorted(cache.glob("*/*.safetensors"))
    assert files, "the first run wrote no cached tokens"
    mtimes = {p: p.stat().st_mtime_ns for p in files}
    run_task(tiny_cfg(*common, run="b"))
    assert sorted(cache.glob("*/*.safetensors")) == files  # same inputs, same keys: nothing new computed
    assert all(p.stat().st_mtime_ns >= mtimes[p] for p in files)
    a, b = (json.loads((tmp_path / r / "metrics.json").read_text()) for r in ("a", "b"))
    assert a["status"] == b["status"] == "ok"
    assert a["sc_iou"] == b["sc_iou"] and a["ssc_miou"] == b["ssc_miou"]


def test_a_trainable_vfm_runs_uncached_with_a_warning(caplog):
    """A sweep sets vfm_cache for every row: Table 2's trainable ResNet baseline must still train, uncached."""
    from vg3s.engine.build import build_model
    from vg3s.registry.compose import compose
    from vg3s.vfm.token_cache import CachedVFM

    from .conftest import TINY_MODEL

    keys = [o for o in TINY_MODEL if not o.startswith(("+vfm=", "+adapter=", "adapter.", "vfm."))]
    cfg = compose(["+vfm=resnet101", "+adapter=fpn", *keys, "vfm_cache.enabled=true", "data.image_size=[32,64]"])
    with caplog.at_level("WARNING", logger="vg3s"):
        model, _ = build_model(cfg)
    assert not isinstance(model.vfm, CachedVFM) and not model.vfm.frozen
    assert "is trainable (vfm.frozen=false), so its tokens change at every step and are not cached" in caplog.text
    frozen, _ = build_model(compose([*TINY_MODEL, "vfm_cache.enabled=true", "data.image_size=[28,56]"]))
    assert isinstance(frozen.vfm, CachedVFM)
