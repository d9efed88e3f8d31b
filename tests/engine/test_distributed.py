"""``torchrun --nproc_per_node=2 -m vg3s ...`` and two SLURM-style tasks: DDP on gloo, one shared run directory,
reduced metrics, restarts, a stop signal to one rank."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from vg3s.engine.app import run_task
from vg3s.engine.checkpoint import load_checkpoint

from .conftest import TINY

DDP_STEPS = 6
DDP = [*TINY, f"train.max_steps={DDP_STEPS}", "train.ckpt_every=2", "train.eval_every=100"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
# torch shares its rendezvous store with the workers by default, and a restarted group can then read the
# dead group's addresses from it (pytorch/pytorch#135712): elastic restarts need a fresh store per round
ELASTIC_ENV = {**ENV, "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1"}


def _torchrun(*args: str) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", *args]


def _wait_for_first_checkpoint(run: Path, procs: list[subprocess.Popen], log: Path) -> None:
    """Until ``run`` holds its step-2 checkpoint, while every process in ``procs`` still runs (3 minutes at most)."""
    deadline = time.monotonic() + 180
    while not (run / "checkpoints" / "step_00000002.pt").exists():
        assert all(p.poll() is None for p in procs) and time.monotonic() < deadline, log.read_text()[-3000:]
        time.sleep(0.02)


@pytest.fixture(scope="module")
def ddp_run(synthetic_cache, tmp_path_factory) -> Path:
    """An uninterrupted two-process run (timestamped Hydra directories), its frozen VFM run by each rank's loader
    worker (``train.vfm_in_workers=true``; ``null`` leaves it in the step under DDP); returns its run directory."""
    cwd = tmp_path_factory.mktemp("ddp")
    proc = subprocess.run(_torchrun("-m", "vg3s", *DDP, "train.vfm_in_workers=true",
                                    f"data.synthetic.cache_dir={synthetic_cache}"), cwd=cwd,
                          env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # each process composed its own timestamped Hydra directory; only rank 0's remains
    runs = sorted(p for p in (cwd / "outputs").glob("*/*") if p.is_dir())
    assert len(runs) == 1, runs
    return runs[0]


def test_two_process_run_shares_one_directory_and_reduces_metrics(ddp_run, tmp_path, tiny_cfg):
    run = ddp_run
    m = json.loads((run / "metrics.json").read_text())
    assert m["status"] == "ok" and m["world_size"] == 2 and m["steps"] == DDP_STEPS and m["vfm_in_workers"]
    assert (run / "checkpoints" / "last.pt").is_file() and (run / "curves.csv").is_file()
    # the label prior (train shards summed over ranks) and the val confusion sums (one sample per rank)
    # were reduced: a single process evaluating the same checkpoint gets exactly the same baselines
    run_task(tiny_cfg("task=eval", f"ckpt={run}", run="single"))
    single = json.loads((tmp_path / "single" / "metrics.json").read_text())
    assert single["baselines"] == m["baselines"]  # integer confusion sums: exactly equal
    assert single["baselines"]["most_frequent"]["sc_iou"] > 0


def _worker(agent_pid: int, rank: int) -> int:
    """PID of the worker process of ``rank`` that the torchrun agent ``agent_pid`` started (Linux /proc)."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            ppid = int(re.search(r"^PPid:\s+(\d+)", (proc / "status").read_text(), re.M).group(1))
            env = (proc / "environ").read_bytes().split(b"\0")
        except (OSError, AttributeError):
            continue
        if ppid == agent_pid and f"RANK={rank}".encode() in env:
            return int(proc.name)
    raise AssertionError(f"no rank {rank} worker under torchrun pid {agent_pid}")


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="finds the worker processes through /proc")
def test_elastic_restart_resumes_every_rank_from_the_same_checkpoint(ddp_run, synthetic_cache, tmp_path):
    # torchrun --max-restarts=1 with a stable run directory and resume=auto: one rank is SIGKILLed after
    # the first checkpoint, the agent restarts the group, and every rank continues from rank 0's choice
    out = tmp_path / "torchrun.txt"
    run = tmp_path / "outputs" / "runs" / "elastic"
    cmd = _torchrun("--max-restarts=1", "--monitor-interval=0.1", "-m", "vg3s", *DDP,
                    f"data.synthetic.cache_dir={synthetic_cache}", "run_name=elastic", "resume=auto")
    with open(out, "w") as f:
        proc = subprocess.Popen(cmd, cwd=tmp_path, env=ELASTIC_ENV, stdout=f, stderr=subprocess.STDOUT)
    _wait_for_first_checkpoint(run, [proc], out)
    os.kill(_worker(proc.pid, rank=1), signal.SIGKILL)
    assert proc.wait(timeout=300) == 0, out.read_text()[-3000:]
    text = out.read_text()
    assert "TORCHELASTIC_RESTART_COUNT=1" in text  # the restarted group says so in its first log line
    resumed = re.findall(r"rank (\d) resumed from (\S+) at step (\d+)", text)
    assert sorted(r for r, _, _ in resumed) == ["0", "1"], resumed
    assert len({(p, s) for _, p, s in resumed}) == 1 and 2 <= int(resumed[0][2]) < DDP_STEPS, resumed
    m = json.loads((run / "metrics.json").read_text())
    assert m["status"] == "ok" and m["steps"] == DDP_STEPS and m["world_size"] == 2
    a, b = load_checkpoint(ddp_run / "checkpoints" / "last.pt"), load_checkpoint(run / "checkpoints" / "last.pt")
    for k in a["model"]:
        torch.testing.assert_close(b["model"][k], a["model"][k], rtol=1e-5, atol=1e-6, msg=lambda s, k=k: f"{k}: {s}")


def test_launch_env_reads_torchrun_and_slurm_steps():
    from vg3s.engine.distributed import first_host, launch_env

    torchrun = {"RANK": "3", "WORLD_SIZE": "8", "LOCAL_RANK": "3", "MASTER_ADDR": "h", "MASTER_PORT": "1", "X": "y"}
    assert launch_env(torchrun) == {k: v for k, v in torchrun.items() if k != "X"}
    step = {"SLURM_STEP_ID": "0", "SLURM_STEP_NUM_TASKS": "16", "SLURM_PROCID": "9", "SLURM_LOCALID": "1",
            "SLURM_STEP_NODELIST": "gpu[07-08]", "SLURM_JOB_ID": "123456", "SLURM_NTASKS": "16"}
    assert launch_env(step) == {"RANK": "9", "WORLD_SIZE": "16", "LOCAL_RANK": "1", "MASTER_ADDR": "gpu07",
                                "MASTER_PORT": str(15000 + (31 * 123456 + 0) % 17000)}
    assert launch_env(step | {"MASTER_ADDR": "10.0.0.1", "MASTER_PORT": "29500"})["MASTER_ADDR"] == "10.0.0.1"
    batch_script = {k: v for k, v in step.items() if k != "SLURM_STEP_ID"}  # sbatch's shell: one process
    assert launch_env(batch_script) == {} == launch_env(step | {"SLURM_STEP_NUM_TASKS": "1"}) == launch_env({})
    assert launch_env(step | {"VG3S_SLURM_DDP": "0"}) == {}  # the tasks of a step as separate runs
    assert [first_host(s) for s in ("node[1-3]", "rack1-n[003,005-006],x9", "a1,b2", "solo", "n[01-02]-ib")] == [
        "node1", "rack1-n003", "a1", "solo", "n01-ib"]


@pytest.mark.slow
def test_srun_tasks_form_a_group_and_stop_together_when_one_is_signalled(synthetic_cache, tmp_path):
    """Two processes with the variables of a two-task ``srun`` step: they join one group; SIGUSR1 to rank 1 alone
    (a scheduler's time-limit warning) stops both at the same read-back point, with a checkpoint."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run = tmp_path / "outputs" / "runs" / "srun"
    cmd = [sys.executable, "-m", "vg3s", *DDP, "train.max_steps=400", f"data.synthetic.cache_dir={synthetic_cache}",
           "run_name=srun"]
    step = {"SLURM_STEP_ID": "0", "SLURM_STEP_NUM_TASKS": "2", "SLURM_STEP_NODELIST": "localhost",
            "SLURM_JOB_ID": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
    logs = [tmp_path / f"rank{r}.txt" for r in (0, 1)]
    procs = []
    for r, log in enumerate(logs):
        with open(log, "w") as f:
            procs.append(subprocess.Popen(cmd, cwd=tmp_path, stdout=f, stderr=subprocess.STDOUT,
                                          env={**ENV, **step, "SLURM_PROCID": str(r), "SLURM_LOCALID": str(r)}))
    _wait_for_first_checkpoint(run, procs, logs[0])
    procs[1].send_signal(signal.SIGUSR1)
    assert [p.wait(timeout=180) for p in procs] == [0, 0], logs[0].read_text()[-2000:] + logs[1].read_text()[-2000:]
    m = json.loads((run / "metrics.json").read_text())
    assert m["status"] == "interrupted" and m["world_size"] == 2 and 2 <= m["steps"] < 400
    assert load_checkpoint(run / "checkpoints" / "last.pt")["progress"]["step"] == m["steps"]
    assert "received SIGUSR1" in logs[1].read_text() and "received SIGUSR1" not in logs[0].read_text()


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="finds the worker processes through /proc")
def test_a_signal_to_torchrun_and_its_workers_checkpoints_once(synthetic_cache, tmp_path):
    """SLURM signals every process of a step (``scancel --signal``, pre-emption's SIGTERM), so under ``srun torchrun``
    each worker gets SIGTERM from SLURM and again from torchrun, which forwards it. That is one stop request: the
    group checkpoints and records ``interrupted`` instead of aborting on the second copy."""
    run = tmp_path / "outputs" / "runs" / "twice"
    out = tmp_path / "torchrun.txt"
    cmd = _torchrun("-m", "vg3s", *DDP, "train.max_steps=400", f"data.synthetic.cache_dir={synthetic_cache}",
                    "run_name=twice")
    with open(out, "w") as f:
        proc = subprocess.Popen(cmd, cwd=tmp_path, env=ENV, stdout=f, stderr=subprocess.STDOUT)
    _wait_for_first_checkpoint(run, [proc], out)
    for pid in (_worker(proc.pid, rank=0), _worker(proc.pid, rank=1), proc.pid):  # as SLURM's cgroup-wide kill
        os.kill(pid, signal.SIGTERM)
    proc.wait(timeout=180)
    m = json.loads((run / "metrics.json").read_text())
    assert m["status"] == "interrupted" and 2 <= m["steps"] < 400, out.read_text()[-3000:]
    assert load_checkpoint(run / "checkpoints" / "last.pt")["progress"]["step"] == m["steps"]
    assert "KeyboardInterrupt" not in out.read_text()
