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
