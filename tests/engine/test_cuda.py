"""The whole pipeline on a CUDA device (``pytest -m gpu`` on a GPU machine; ``bench_gpu.py`` runs it first): a
tiny training run in float32 and in bf16 autocast, then evaluation, on the Triton kernels."""

from __future__ import annotations

import json
import math

import pytest
import torch

from vg3s.engine.app import run_task
from vg3s.engine.checkpoint import load_checkpoint

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="no CUDA device here: the pipeline-on-CUDA runs are checked on a GPU machine (pytest -m gpu)")]


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_a_tiny_run_trains_and_evaluates_on_cuda(tiny_cfg, tmp_path, precision):
    run_task(tiny_cfg("device=cuda", "kernels.backend=native", f"train.precision={precision}", "train.max_steps=4",
                      "train.sync_every=2", "eval.baselines=false", "train.eval_every=100"))
    run = tmp_path / "run"
    m = json.loads((run / "metrics.json").read_text())
    assert m["status"] == "ok" and m["steps"] == 4 and m["skipped_steps"] == 0
    assert math.isfinite(m["loss_last"]) and 0.0 <= m["ssc_miou"] <= 1.0
    ckpt = load_checkpoint(run / "checkpoints" / "last.pt")
    assert ckpt["progress"]["step"] == 4
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())
