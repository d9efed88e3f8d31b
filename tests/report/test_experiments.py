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
# two of the mini-study's three seeds (a command-line sweep of a key replaces the preset's); Table 5 needs nothing:
# the demo's deep VFMs (N = 12) take K = 1, 3, 4 and 6
EXTRA = {"ministudy": ["seed=0,1"]}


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


@pytest.mark.parametrize("table", ["table2", "table3", "table4", "table5"])
def test_the_tables_train_their_demo_schedule_and_the_paper_preset_its_own(table):
    from vg3s.engine.configs import TrainConfig
    from vg3s.registry.compose import compose

    demo = compose([f"+experiment={table}"]).train
    assert (demo.epochs, demo.eval_every, demo.ckpt_every) == (3, 288, 288)
    assert demo.lr == TrainConfig.presets["demo"]["lr"]  # the rest of the demo preset stays
    paper = compose([f"+experiment={table}", "preset=paper"]).train
    assert (paper.epochs, paper.eval_every) == (TrainConfig.epochs, TrainConfig.eval_every)
    assert compose(["+vfm=vggt", "+adapter=hgfa"]).train.epochs == TrainConfig.presets["demo"]["epochs"]


def test_table2_with_controls_gives_every_control_its_own_row():
    from omegaconf import OmegaConf

    from vg3s.registry.compose import compose, conf_dir

    params = OmegaConf.load(conf_dir() / "experiment" / "table2_controls.yaml").hydra.sweeper.params
    pipelines = str(params.pipeline).split(",")
    rows = {}
    for p in pipelines:
        cfg = compose(["+experiment=table2_controls", f"pipeline={p}"])
        rows[p] = (cfg.report.table, cfg.report.row)
    assert {t for t, _ in rows.values()} == {"table2"}
    assert len({r for _, r in rows.values()}) == len(pipelines) == 9  # no two pipelines share a row
    assert [rows[p][1] for p in ("gaussianformer2", "vggt_hgfa", "vggt_random_hgfa", "dinov2_random_hgfa",
                                 "dinov2_sup2d_hgfa")] == ["resnet101", "vggt", "vggt_random", "dinov2_random",
                                                           "dinov2_sup2d"]
    assert {r.key for r in TABLES["table2"].rows} <= {r for _, r in rows.values()}  # the paper's six are there
