"""vg3s.engine.data: the frozen VFM in the loader workers (``train.vfm_in_workers``) and the workers' signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from vg3s.engine.app import run_task
from vg3s.engine.data import TokenCollate, eval_loader, train_loader, vfm_in_workers
from vg3s.engine.distributed import DistInfo
from vg3s.engine.signals import STOP_SIGNALS
from vg3s.engine.tasks import setup_pipeline
from vg3s.errors import ConfigError


@pytest.fixture
def tiny_pipe(tiny_cfg):
    cfg = tiny_cfg()
    return cfg, setup_pipeline(cfg, DistInfo(), torch.device("cpu"))


def test_worker_tokens_are_the_models_and_the_model_uses_them(tiny_pipe):
    cfg, pipe = tiny_pipe
    model = pipe.model
    loader = eval_loader(pipe.val_ds, batch_size=1, dist=DistInfo(), num_workers=0, vfm=model.vfm)
    assert loader.num_workers == 1  # at least one worker runs the VFM
    batch = next(iter(loader))
    here = model.vfm(batch.images)
    assert batch.tokens is not None and batch.tokens.grids == here.grids and batch.tokens.strides == here.strides
    for a, b in zip(batch.tokens.layers, here.layers, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    outs = []
    for tokens in (None, batch.tokens):
        torch.manual_seed(0)  # the lifter samples its anchors
        with torch.no_grad():
            outs.append(model(batch.images, batch.lidar2img, tokens).probs)
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-5, atol=1e-6)


def test_the_collate_runs_the_vfm_under_the_training_autocast(tiny_pipe):
    _, pipe = tiny_pipe
    samples = [pipe.train_ds[0]]
    vfm = pipe.model.vfm
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        want = vfm(TokenCollate(vfm)(samples).images)
    got = TokenCollate(vfm, "bfloat16")(samples).tokens
    for a, b in zip(got.layers, want.layers, strict=True):
        assert a.dtype == b.dtype
        torch.testing.assert_close(a, b)


class _Frozen(torch.nn.Module):
    def __init__(self, frozen: bool) -> None:
        super().__init__()
        self.frozen = frozen


@pytest.mark.parametrize("setting, device, frozen, threads, world, want", [
    (None, "cpu", True, 2, 1, True),
    (None, "cpu", True, 1, 1, False),  # one thread: the process has no spare core
    (None, "cpu", True, 2, 2, False),  # DDP ranks share the cores out already
    (None, "cuda", True, 2, 1, False),
    (None, "cpu", False, 2, 1, False),  # a trained VFM's forward belongs to the step
    (True, "cpu", True, 1, 2, True),
    (False, "cpu", True, 2, 1, False),
])
def test_where_the_vfm_runs_in_the_workers(setting, device, frozen, threads, world, want):
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        dist = DistInfo(rank=0, world_size=world, local_rank=0)
        assert vfm_in_workers(setting, _Frozen(frozen), torch.device(device), dist) is want
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("device, frozen, named", [("cuda", True, "on cuda"), ("cpu", False, "vfm.frozen=false")])
def test_forcing_the_vfm_into_the_workers_where_it_cannot_run_is_a_config_error(device, frozen, named):
    with pytest.raises(ConfigError, match=named) as e:
        vfm_in_workers(True, _Frozen(frozen), torch.device(device), DistInfo())
    assert "train.vfm_in_workers=false" in str(e.value)


def test_training_and_evaluation_with_the_vfm_in_the_workers_match_the_vfm_in_the_step(tiny_cfg, tmp_path):
    common = ("train.max_steps=4", "train.eval_every=2", "eval.baselines=false", "train.sync_every=1")
    runs = {}
    for setting in ("true", "false"):
        run_task(tiny_cfg(*common, f"train.vfm_in_workers={setting}", run=setting))
        runs[setting] = json.loads((tmp_path / setting / "metrics.json").read_text())
    on, off = runs["true"], runs["false"]
    assert (on["vfm_in_workers"], off["vfm_in_workers"]) == (True, False)
    assert on["steps"] == off["steps"] == 4
    for key in ("loss_first", "loss_last", "sc_iou", "ssc_miou"):
        assert on[key] == pytest.approx(off[key], rel=1e-4, abs=1e-6), key


class _Probe(torch.utils.data.Dataset):
    """Samples that record, in their meta, the loading process's pid and handlers of the stop signals but SIGTERM."""

    def __init__(self, n: int = 2) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        handlers = {s.name: signal.getsignal(s) for s in STOP_SIGNALS if s != signal.SIGTERM}
        return {"images": torch.zeros(1, 1, 3, 4, 4), "lidar2img": torch.eye(4).expand(1, 1, 4, 4),
                "occupancy": None, "meta": {"pid": os.getpid(), **handlers}}


def test_loader_workers_outlive_the_stop_signals_the_main_process_checkpoints_on():
    """SLURM signals every process of a job step and a Ctrl-C the whole process group: a worker must keep serving
    batches, since the main process may need a few more before its checkpoint (a DDP group stops at its next
    read-back)."""
    loader = train_loader(_Probe(8), batch_size=1, seed=0, dist=DistInfo(), num_workers=1)
    loader.sampler.set_epoch(0)
    batches = iter(loader)
    first = next(batches).meta[0]
    assert {first[s.name] for s in STOP_SIGNALS if s != signal.SIGTERM} == {signal.SIG_IGN}
    for s in STOP_SIGNALS:
        os.kill(first["pid"], s)
    time.sleep(0.5)
    assert len([b.meta[0]["pid"] for b in batches]) == 7  # the rest of the epoch, from the same worker


def test_a_process_exits_with_its_vfm_loader_still_open(tmp_path):
    """A run that fails mid-epoch keeps its loader iterator alive in the traceback until the interpreter exits:
    the workers must still end then (multiprocessing terminates them with SIGTERM, which they heed once the main
    process exits)."""
    script = tmp_path / "open_loader.py"
    script.write_text(textwrap.dedent("""
        import torch
        from vg3s.engine.data import train_loader
        from vg3s.engine.distributed import DistInfo

        class Samples(torch.utils.data.Dataset):
            def __len__(self):
                return 4

            def __getitem__(self, i):
                return {"images": torch.zeros(1, 1, 3, 4, 4), "lidar2img": torch.eye(4).expand(1, 1, 4, 4),
                        "occupancy": None, "meta": {}}

        loader = train_loader(Samples(), batch_size=1, seed=0, dist=DistInfo(), num_workers=1,
                              vfm=torch.nn.Identity())
        loader.sampler.set_epoch(0)
        it = iter(loader)
        next(it)
        print("one batch")
    """))
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "one batch" in proc.stdout, proc.stderr[-2000:]
