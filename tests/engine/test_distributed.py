"""``torchrun --nproc_per_node=2 -m vg3s ...``: DDP on gloo, one shared run directory, reduced metrics."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from vg3s.engine.app import run_task

from .conftest import TINY


def test_two_process_run_shares_one_directory_and_reduces_metrics(synthetic_cache, tmp_path, tiny_cfg):
    overrides = [*TINY, f"data.synthetic.cache_dir={synthetic_cache}", "train.max_steps=4", "train.eval_every=100"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           "-m", "vg3s", *overrides], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # each process composed its own timestamped Hydra directory; only rank 0's remains
    runs = sorted(p for p in (tmp_path / "outputs").glob("*/*") if p.is_dir())
    assert len(runs) == 1, runs
    run = runs[0]
    m = json.loads((run / "metrics.json").read_text())
    assert m["status"] == "ok" and m["world_size"] == 2 and m["steps"] == 4
    assert (run / "checkpoints" / "last.pt").is_file() and (run / "curves.csv").is_file()
    # the label prior (train shards summed over ranks) and the val confusion sums (one sample per rank)
    # were reduced: a single process evaluating the same checkpoint gets exactly the same baselines
    run_task(tiny_cfg("task=eval", f"ckpt={run}", run="single"))
    single = json.loads((tmp_path / "single" / "metrics.json").read_text())
    assert single["baselines"] == m["baselines"]  # integer confusion sums: exactly equal
    assert single["baselines"]["most_frequent"]["sc_iou"] > 0
