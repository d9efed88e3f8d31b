"""Crash test: a training subprocess SIGKILLed again and again, each time restarted with ``resume=auto``.

Five kills (two inside a checkpoint write, one during start-up, two at random moments after a step),
then the newest checkpoint is truncated; the run still finishes with the weights, best checkpoint and
curves of an uninterrupted run, and leaves no temporary file behind.
"""

from __future__ import annotations

import csv
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from vg3s.engine.checkpoint import PAUSE_ENV, CheckpointDir, load_checkpoint

from .conftest import TINY

STEPS, EVERY = 12, 2
# train.sync_every=1: the kill points follow the per-step log lines, so they must be written after every step
# (read back in bursts, a step's line comes just before the next checkpoint write and the kill lands inside it)
TRAIN = [f"train.max_steps={STEPS}", f"train.ckpt_every={EVERY}", "train.keep_last=2", "train.eval_every=6",
         "eval.baselines=false", "train.sync_every=1"]


def _newest_step(run: Path) -> int:
    steps = CheckpointDir(run / "checkpoints").steps()
    return steps[0][0] if steps else 0


def _attempt(args: list[str], cwd: Path, env: dict[str, str], log: Path, out: Path,
             until: Callable[[str], bool] | None, delay: float = 0.0) -> subprocess.Popen:
    """Start the training command; SIGKILL it ``delay`` s after ``until(new log text)`` holds (None: at once)."""
    offset = log.stat().st_size if log.exists() else 0
    with open(out, "w") as f:
        proc = subprocess.Popen(args, cwd=cwd, env=env, stdout=f, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while until is not None and not until(log.read_text()[offset:] if log.exists() else ""):
        assert proc.poll() is None, f"the run ended before the kill point:\n{out.read_text()[-3000:]}"
        assert time.monotonic() < deadline, f"kill point not reached:\n{out.read_text()[-3000:]}"
        time.sleep(0.02)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, f"not killed (exit {proc.returncode}):\n{out.read_text()[-3000:]}"
    return proc


def _curve(run: Path, tag: str) -> list[tuple[int, float]]:
    with open(run / "curves.csv") as f:
        return [(int(r["step"]), float(r["value"])) for r in csv.DictReader(f) if r["tag"] == tag]


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_repeated_sigkill_with_auto_resume_matches_an_uninterrupted_run(synthetic_cache, tmp_path):
    t0 = time.perf_counter()
    run = tmp_path / "outputs" / "runs" / "crash"
    log = run / "vg3s.log"
    args = [sys.executable, "-m", "vg3s", *TINY, f"data.synthetic.cache_dir={synthetic_cache}", *TRAIN,
            "run_name=crash", "resume=auto"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    env.pop(PAUSE_ENV, None)
    # the uninterrupted reference: the same command in another process (same thread count, so the same
    # float sums), run beside the crashing one on the second core
    ref_out = tmp_path / "straight.txt"
    with open(ref_out, "w") as f:
        ref = subprocess.Popen([*args[:-2], "run_name=straight"], cwd=tmp_path, env=env, stdout=f,
                               stderr=subprocess.STDOUT)
    rng = random.Random(19)
    kills = []
    for i, kind in enumerate(["write", "step", "start", "write", "step"]):
        done = _newest_step(run)
        out = tmp_path / f"attempt{i}.txt"
        if kind == "write":  # inside the next checkpoint write: temporary file complete, not yet renamed
            target = done - done % EVERY + EVERY
            name = f".step_{target:08d}.pt."

            def until(text: str, name=name) -> bool:
                return "pausing before renaming" in text and name in text

            _attempt(args, tmp_path, {**env, PAUSE_ENV: "60"}, log, out, until)
            assert any(p.name.startswith(name) for p in (run / "checkpoints").iterdir())  # killed mid-write
        elif kind == "step":  # at a random moment after a random step
            target = rng.randint(done + 1, done + 3) if i < 4 else rng.randint(9, 11)

            def until(text: str, target=target) -> bool:
                return f"step {target}/{STEPS} " in text

            _attempt(args, tmp_path, env, log, out, until, delay=rng.uniform(0.0, 0.15))
        else:  # during start-up
            _attempt(args, tmp_path, env, log, out, None, delay=rng.uniform(0.5, 2.5))
        kills.append((kind, target if kind != "start" else None, done, round(time.perf_counter() - t0, 1)))
    # a newest checkpoint cut short (a full disk, a node lost while copying): detected, the previous one used
    steps = CheckpointDir(run / "checkpoints").steps()
    assert len(steps) == 2, (kills, steps)
    (newest, bad), (previous, _) = steps
    size = bad.stat().st_size
    os.truncate(bad, size // 2)
    offset = log.stat().st_size
    final = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stdout[-3000:] + final.stderr[-3000:]
    text = log.read_text()[offset:]
    assert f"checkpoint {bad} is unusable, trying the previous one" in text
    assert f"resumed from {run / 'checkpoints' / f'step_{previous:08d}.pt'} at step {previous}" in text
    assert "removed 1 temporary file(s) left by a killed run" in log.read_text()  # after each mid-write kill
    crash_s = time.perf_counter() - t0

    assert ref.wait(timeout=300) == 0, ref_out.read_text()[-3000:]
    straight = tmp_path / "outputs" / "runs" / "straight"
    a, b = load_checkpoint(straight / "checkpoints" / "last.pt"), load_checkpoint(run / "checkpoints" / "last.pt")
    assert b["progress"]["step"] == STEPS
    for k in a["model"]:
        torch.testing.assert_close(b["model"][k], a["model"][k], rtol=1e-5, atol=1e-6, msg=lambda s, k=k: f"{k}: {s}")
    # the best checkpoint and the curves survived the kills too: every step's loss is there once
    best_a, best_b = (load_checkpoint(d / "checkpoints" / "best.pt") for d in (straight, run))
    assert best_b["progress"]["best_step"] == best_a["progress"]["best_step"]
    assert best_b["progress"]["best_ssc_miou"] == pytest.approx(best_a["progress"]["best_ssc_miou"], abs=1e-6)
    loss_a, loss_b = _curve(straight, "train/loss"), _curve(run, "train/loss")
    assert [s for s, _ in loss_b] == list(range(1, STEPS + 1))
    assert [v for _, v in loss_b] == pytest.approx([v for _, v in loss_a], rel=1e-4)
    # nothing half-written is left; the cut file was set aside, not reused
    assert not [p for p in run.rglob("*") if p.name.endswith(".tmp")]
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == sorted(["best.pt", "last.pt", f"step_{STEPS - EVERY:08d}.pt", f"step_{STEPS:08d}.pt",
                            f"{bad.name}.corrupt"]), names
    assert (run / "checkpoints" / "last.pt").samefile(run / "checkpoints" / f"step_{STEPS:08d}.pt")
    print(f"crash test: {len(kills)} kills {kills}, crash + resume part {crash_s:.1f} s, total "
          f"{time.perf_counter() - t0:.1f} s")
