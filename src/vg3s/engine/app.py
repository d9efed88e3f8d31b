"""The Hydra task: ``python -m vg3s +vfm=NAME +adapter=NAME [task=train|eval|predict] [key=value ...]``.

Every task writes into one run directory (Hydra's output directory, or ``run_dir=...``):

* ``config.yaml``: the resolved config; ``vg3s.log``: the log;
* ``metrics.json``: status (``ok`` / ``interrupted`` / ``failed`` with the error), SC IoU, SSC mIoU and
  per-class IoU (fractions), trivial-predictor baselines, parameter counts, timings; written in a
  ``finally`` block, so a failed job leaves its status too;
* train: ``checkpoints/last.pt`` and ``curves.csv``; eval: ``table.md``; predict: ``predictions/`` and
  ``pictures/``.

Under ``torchrun`` rank 0 chooses the run directory and broadcasts it; only rank 0 writes.

The run directory is ``run_dir`` when set, else Hydra's ``hydra.run.dir``: ``outputs/DATE/TIME`` by default,
``outputs/runs/NAME`` with ``run_name=NAME`` (a stable directory that a requeued or restarted job with
``resume=auto`` continues in place; ``conf/config.yaml``, resolver ``vg3s_run_dir``).
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import torch
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from vg3s.engine.build import resolved_yaml
from vg3s.engine.distributed import broadcast_object, init_distributed, shutdown_distributed
from vg3s.engine.memory import freed_memory_retained
from vg3s.engine.outputs import attach_log_file, detach_log_file, write_json
from vg3s.engine.resume import refuse_fresh_start
from vg3s.engine.signals import deliver_deferred_signals
from vg3s.engine.tasks import TASKS, seed_everything
from vg3s.fileio import atomic_write_text
from vg3s.ops.dispatch import kernel_backend
from vg3s.registry import list_plugins
from vg3s.registry.schema import check
from vg3s.system.threads import limit_threads

try:  # POSIX only: the peak RSS is simply not recorded elsewhere (Windows)
    import resource
except ImportError:  # pragma: no cover - not on the CI platform
    resource = None

log = logging.getLogger("vg3s")

__all__ = ["run", "run_task", "missing_selection_message", "resolve_run_dir", "peak_rss_gib"]


def missing_selection_message(cfg: DictConfig) -> str | None:
    """A how-to message when ``+vfm=`` or ``+adapter=`` is missing, else ``None``."""
    missing = [g for g in ("vfm", "adapter") if OmegaConf.select(cfg, g) is None]  # data has a default
    if not missing:
        return None
    lines = [f"choose {' and '.join('+' + g + '=NAME' for g in missing)}; for example:",
             "  python -m vg3s +vfm=vggt +adapter=hgfa", ""]
    for g in missing:
        names = sorted({p.name for p in list_plugins(g)})
        lines.append(f"available {g} plugins: {', '.join(names) or '(none)'}")
    lines.append("(`python -m vg3s plugins` shows their distributions and status)")
    return "\n".join(lines)


def run(cfg: DictConfig) -> float | None:
    """Entry point of the Hydra app; returns the SSC mIoU (for sweepers) or ``None``."""
    msg = missing_selection_message(cfg)
    if msg is not None:
        print(msg)
        return None
    return run_task(cfg)


def _hydra_dir() -> Path | None:
    if not HydraConfig.initialized():
        return None
    hc = HydraConfig.get()
    out = OmegaConf.select(hc, "runtime.output_dir", default=None)
    return Path(out) if out else Path(hc.run.dir)


def _in_multirun() -> bool:
    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def resolve_run_dir(cfg: DictConfig, dist) -> Path:
    """``run_dir`` if set, else Hydra's output directory; under DDP every rank gets rank 0's choice.

    Each ``torchrun`` process composes its own config, so Hydra gives each a different timestamped
    directory; the non-zero ranks delete theirs when it holds nothing but Hydra's bookkeeping.
    """
    own = Path(cfg.run_dir) if cfg.run_dir else _hydra_dir()
    own = own or Path("outputs") / time.strftime("%Y-%m-%d/%H-%M-%S")
    chosen = Path(broadcast_object(str(own.resolve())))
    if not dist.is_main and own.resolve() != chosen and own.is_dir():
        leftovers = [p for p in own.iterdir() if p.name != ".hydra" and p.suffix != ".log"]
        if not leftovers:
            shutil.rmtree(own, ignore_errors=True)
    if not dist.is_main:  # a stable directory (run_name) is every rank's Hydra directory: rank 0 alone logs there
        detach_log_file(chosen, log)
    if dist.is_main:
        chosen.mkdir(parents=True, exist_ok=True)
    return chosen


def peak_rss_gib() -> float:
    """This process's peak resident memory in GiB (``nan`` where the platform does not report it)."""
    if resource is None:
        return math.nan
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # Linux: KiB
    return kib / 2**20


def run_task(cfg: DictConfig) -> float | None:
    """Run ``cfg.task`` with a ``metrics.json`` record that is written whatever happens.

    The config is checked first (every problem at once, :func:`vg3s.registry.schema.check`): a sweep's jobs
    differ from what the command-line check saw. ``kernels.backend`` and, on CPU, ``retain_freed_memory``
    apply for the duration of the run.
    """
    check(cfg, what="config")
    task = str(cfg.task)
    t0 = time.perf_counter()
    dist, device = init_distributed(str(cfg.device))
    if device.type == "cpu":
        limit_threads()
    record: dict[str, Any] = {"status": "running", "error": None, "task": task,
                              "vfm": _choice(cfg, "vfm"), "adapter": _choice(cfg, "adapter"),
                              "preset": cfg.preset.name, "dataset": str(cfg.data.name),
                              "report": OmegaConf.to_container(cfg.report, resolve=True) if cfg.report else None,
                              "world_size": dist.world_size, "device": str(device), "timings": {}}
    handler = None
    run_dir = None
    try:
        with freed_memory_retained(device.type == "cpu" and cfg.retain_freed_memory), \
                kernel_backend(cfg.kernels.backend):  # every op of the task
            chosen = resolve_run_dir(cfg, dist)
            if task == "train" and cfg.resume is None:  # before anything of this run is written there
                refuse_fresh_start(chosen)
            run_dir = chosen
            if dist.is_main:
                handler = attach_log_file(run_dir, log)
                atomic_write_text(run_dir / "config.yaml", resolved_yaml(cfg))
            log.info("task=%s run dir %s (world size %d, %s)%s", task, run_dir, dist.world_size, device,
                     _restart_note())
            seed_everything(int(cfg.seed))
            record.update(TASKS[task](cfg, run_dir, dist, device, record))
        if record["status"] == "running":
            record["status"] = "ok"
    except BaseException as e:
        record["status"] = "failed"
        record["error"] = f"{type(e).__name__}: {e}"
        log.error("task %s failed: %s", task, record["error"])
        if not _in_multirun() or not isinstance(e, Exception):
            raise
    finally:
        record["timings"]["total_s"] = time.perf_counter() - t0
        record["timings"]["peak_rss_gib"] = peak_rss_gib()
        if device.type == "cuda":
            record["timings"]["peak_cuda_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
        if dist.is_main and run_dir is not None:
            write_json(run_dir / "metrics.json", record)
        if handler is not None:
            log.removeHandler(handler)
            handler.close()
        shutdown_distributed()
        deliver_deferred_signals()  # e.g. submitit's requeue handler, now that the checkpoint is written
    return record.get("ssc_miou")


def _restart_note() -> str:
    """``", restarted: TORCHELASTIC_RESTART_COUNT=N"`` (or SLURM_RESTART_COUNT) for a restarted job, else ``""``."""
    notes = [f"{var}={os.environ[var]}" for var in ("TORCHELASTIC_RESTART_COUNT", "SLURM_RESTART_COUNT")
             if os.environ.get(var, "0") not in ("", "0")]
    return f", restarted: {', '.join(notes)}" if notes else ""


def _choice(cfg: DictConfig, group: str) -> str | None:
    if HydraConfig.initialized():
        return OmegaConf.select(HydraConfig.get(), f"runtime.choices.{group}", default=None)
    return None

