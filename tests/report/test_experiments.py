"""Every paper-table sweep preset runs end to end (a few steps, tiny settings) and yields its table."""

from __future__ import annotations

import csv
import os
import subprocess
import sys

import pytest

from vg3s.report.paper import TABLES

# tiny but real: every VFM / adapter of the presets is built, trained for 2 steps and evaluated
TINY = [
    "data.synthetic.num_train=2", "data.synthetic.num_val=1", "data.synthetic.frames_per_scene=1",
    "data.synthetic.native_size=[112,224]", "data.image_size=[112,224]",
    "data.grid.pc_range=[-20,-20,-4,20,20,4]", "data.grid.voxel_size=2.0",
    "decoder.num_gaussians=48", "decoder.num_random=16", "decoder.num_blocks=1", "decoder.dim=32",
    "decoder.ffn_dim=64", "decoder.depth_bins=16", "train.max_steps=2", "train.warmup_iters=1",
    "train.log_every=1", "train.tensorboard=false", "predict.num_samples=1",
]
# K = 3 and 6 must divide the VFM depth: small has N = 12; two of the mini-study's three seeds (a command-line sweep
# of a key replaces the preset's)
EXTRA = {"table5": ["vfm.variant=small"], "ministudy": ["seed=0,1"]}


@pytest.mark.slow
@pytest.mark.parametrize("table", sorted(TABLES))
def test_experiment_preset_sweep(table, tmp_path, synthetic_cache):
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "vg3s", "--multirun", f"+experiment={table}", f"hydra.sweep.dir={sweep}",
           f"data.synthetic.cache_dir={synthetic_cache}", *TINY, *EXTRA.get(table, [])]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    with (sweep / "table.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["key"] for r in rows] == [r.key for r in TABLES[table].rows]
    seeds = "2" if table == "ministudy" else "1"  # the mini-study sweeps seeds per row
    assert all(r["status"] == "ok" and r["n"] == seeds for r in rows), rows
    assert all(0.0 <= float(r["sc_iou_mean"]) <= 100.0 for r in rows)
    assert (sweep / "table.png").is_file() and "paper IoU" in (sweep / "table.md").read_text()


def test_joblib_launcher_preset_runs_jobs_in_parallel_processes(tmp_path, synthetic_cache):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "vg3s", "--multirun", "+experiment=table3", "+launcher=joblib",
           f"hydra.sweep.dir={sweep}", f"data.synthetic.cache_dir={synthetic_cache}", *TINY]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                         check=False, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Joblib.Parallel(n_jobs=2" in out.stdout + out.stderr
    with (sweep / "table.csv").open() as f:
        assert [(r["key"], r["status"]) for r in csv.DictReader(f)] == [("hgfa", "ok"), ("dpt", "ok")]


def test_slurm_launcher_preset_composes_for_a_gpu_cluster():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    from vg3s.registry.compose import compose

    cfg = compose(["+experiment=table2", "preset=paper", "+launcher=slurm", "hydra.launcher.partition=gpu"])
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("submitit_launcher.SlurmLauncher")
    assert (launcher.partition, launcher.gpus_per_node, launcher.tasks_per_node) == ("gpu", 1, 1)
    assert launcher.submitit_folder.endswith("/.submitit/%j") and cfg.preset.name == "paper"
