"""The three tasks behind ``task=train|eval|predict``; each returns the fields it adds to ``metrics.json``."""

from __future__ import annotations

import logging
import random
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig

from vg3s.engine.build import build_datasets, build_model, config_diff
from vg3s.engine.checkpoint import load_checkpoint, load_trainable_state, resolve_checkpoint_path
from vg3s.engine.data import eval_loader, vfm_in_workers
from vg3s.engine.distributed import DistInfo, barrier
from vg3s.engine.evaluate import evaluate_labels, evaluate_model, format_table, label_batches, most_frequent_label_map
from vg3s.engine.model import count_parameters
from vg3s.engine.outputs import ScalarWriter
from vg3s.engine.predict import predict
from vg3s.engine.trainer import Trainer
from vg3s.errors import ConfigError
from vg3s.fileio import atomic_write_text

log = logging.getLogger("vg3s")

__all__ = ["TASKS", "Pipeline", "seed_everything", "setup_pipeline", "train_task", "eval_task", "predict_task"]


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@dataclass
class Pipeline:
    model: Any
    image_size: tuple[int, int]
    train_ds: Any
    val_ds: Any
    timings: dict[str, float]


def setup_pipeline(cfg: DictConfig, dist: DistInfo, device: torch.device) -> Pipeline:
    """The seeded model on ``device``, then the datasets (rank 0 first, so synthetic data is generated once).

    The global RNG is re-seeded after the data step, so training draws the same numbers whether the data
    was generated in this run or found in the cache.
    """

    timings: dict[str, float] = {}
    seed_everything(int(cfg.seed))
    t0 = time.perf_counter()
    model, image_size = build_model(cfg)
    model.to(device)
    timings["build_s"] = time.perf_counter() - t0
    data = None
    if dist.is_main:
        data = build_datasets(cfg, image_size)
    barrier()
    if not dist.is_main:
        data = build_datasets(cfg, image_size)
    train_ds, val_ds, timings["data_s"] = data
    seed_everything(int(cfg.seed) + dist.rank)
    log.info("data: %d train / %d val samples of %d frame(s) at %dx%d (%.1f s); model built in %.1f s", len(train_ds),
             len(val_ds), train_ds.num_frames, image_size[0], image_size[1], timings["data_s"], timings["build_s"])
    return Pipeline(model, tuple(image_size), train_ds, val_ds, timings)


def _val_loader(cfg: DictConfig, pipe: Pipeline, dist: DistInfo, device: torch.device):
    """The validation split's loader; its workers run the frozen VFM as in training (``train.vfm_in_workers``)."""
    vfm = pipe.model.vfm
    in_workers = vfm_in_workers(cfg.train.vfm_in_workers, vfm, device, dist)
    return eval_loader(pipe.val_ds, batch_size=int(cfg.eval.batch_size), dist=dist,
                       num_workers=int(cfg.data.num_workers), pin_memory=device.type == "cuda",
                       vfm=vfm if in_workers else None, precision=str(cfg.train.precision))


def _baselines(pipe: Pipeline, dist: DistInfo) -> dict[str, Any]:
    """Metrics of the all-empty and the per-voxel most-frequent-label predictors on the val split."""

    t0 = time.perf_counter()
    shape, labels = pipe.model.grid.shape, pipe.model.labels
    prior = most_frequent_label_map(label_batches(pipe.train_ds, dist), shape, labels)
    out = {
        "all_empty": evaluate_labels(lambda gt: torch.full_like(gt, labels.empty_label),
                                     label_batches(pipe.val_ds, dist), labels),
        "most_frequent": evaluate_labels(lambda gt: prior.expand_as(gt), label_batches(pipe.val_ds, dist), labels),
    }
    log.info("baselines computed in %.1f s", time.perf_counter() - t0)
    return out


def _evaluate_and_report(cfg: DictConfig, pipe: Pipeline, run_dir: Path, dist: DistInfo, device: torch.device,
                         record: dict[str, Any], metrics: dict[str, Any] | None = None) -> dict[str, Any]:
    """The validation metrics (``metrics`` when training already evaluated these weights: evaluation is seeded,
    so it would give the same numbers), the baselines, the table."""
    t0 = time.perf_counter()
    if metrics is None:
        metrics = evaluate_model(pipe.model, _val_loader(cfg, pipe, dist, device), device,
                                 str(cfg.train.precision), int(cfg.seed))
    record["timings"]["eval_s"] = time.perf_counter() - t0
    out: dict[str, Any] = dict(metrics)
    rows = {"model": metrics}
    if cfg.eval.baselines:
        out["baselines"] = _baselines(pipe, dist)
        rows.update({f"baseline: {k}": v for k, v in out["baselines"].items()})
    table = format_table(rows, pipe.model.labels)
    if dist.is_main:
        print(f"\nvalidation ({len(pipe.val_ds)} samples), IoU in %:\n{table}\n", flush=True)
        atomic_write_text(run_dir / "table.md", table + "\n")
    return out


def _load_weights(cfg: DictConfig, model: torch.nn.Module) -> str:

    if cfg.ckpt is None:
        raise ConfigError(f"ckpt: task={cfg.task} needs ckpt=PATH: a checkpoint file (checkpoints/last.pt) or the run "
                         "directory of a training run")
    path = resolve_checkpoint_path(cfg.ckpt)
    ckpt = load_checkpoint(path)
    load_trainable_state(model, ckpt["model"], source=f"checkpoint {path}",
                         config_diff=config_diff(ckpt.get("config"), cfg))
    log.info("loaded %s (step %s)", path, (ckpt.get("progress") or {}).get("step"))
    return str(path)


# --------------------------------------------------------------------------- tasks
def train_task(cfg: DictConfig, run_dir: Path, dist: DistInfo, device: torch.device,
               record: dict[str, Any]) -> dict[str, Any]:

    pipe = setup_pipeline(cfg, dist, device)
    record["timings"].update(pipe.timings)
    record["params"] = count_parameters(pipe.model)
    record["image_size"] = list(pipe.image_size)
    log.info("parameters: %(trainable)d trainable, %(frozen)d frozen", record["params"])
    writer = ScalarWriter(run_dir, tensorboard=bool(cfg.train.tensorboard)) if dist.is_main else None
    val = _val_loader(cfg, pipe, dist, device)
    trainer = Trainer(cfg, pipe.model, pipe.train_ds, run_dir, dist, device, writer=writer,
                      evaluate=lambda m: evaluate_model(m, val, device, str(cfg.train.precision), int(cfg.seed)))
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        status = trainer.fit(resume=cfg.resume)
    finally:
        record["timings"]["train_s"] = time.perf_counter() - t0
        # CPU seconds of every thread: with the wall time, how much a loaded host stretched the run
        record["timings"]["train_cpu_s"] = time.process_time() - c0
        record.update(_train_summary(trainer))
        if writer is not None:
            writer.close()
    if status != "ok":
        return {"status": status}
    done = trainer.last_eval if trainer.last_eval and trainer.last_eval[0] == trainer.state.step else None
    if done:
        log.info("final evaluation: the evaluation at step %d (these weights)", done[0])
    out = _evaluate_and_report(cfg, pipe, run_dir, dist, device, record, None if done is None else done[1])
    trainer.record_eval(out)  # the final weights may be the best ones
    return out | _best_summary(trainer)


def _train_summary(trainer) -> dict[str, Any]:
    times = trainer.step_times[1:] or trainer.step_times  # the first step includes lazy initialisation
    wait = sum(trainer.data_wait_times)
    losses = trainer.state.history.get("loss", [])
    k = max(1, len(losses) // 10)
    return {"steps": trainer.state.step, "total_steps": trainer.total_steps,
            "skipped_steps": trainer.state.skipped_steps,
            "checkpoint": str(trainer.last_good_ckpt) if trainer.last_good_ckpt else None,
            "loss_first": statistics.fmean(losses[:k]) if losses else None,
            "loss_last": statistics.fmean(losses[-k:]) if losses else None,
            # the mean, not the median: on a GPU a step returns once queued and the read-back every
            # train.sync_every steps waits for the queue, so only the sum of a window is the time it took
            "s_per_step": statistics.fmean(times) if times else None,
            "data_wait_s": wait,
            "vfm_in_workers": trainer.vfm_in_workers,
            # the share of the training loop spent waiting for batches (loading, or workers that fall behind)
            "data_wait_share": wait / max(wait + sum(trainer.step_times), 1e-9)} | _best_summary(trainer)


def _best_summary(trainer) -> dict[str, Any]:
    st = trainer.state
    best = trainer.ckpts.best
    return {"best": {"ssc_miou": st.best_ssc_miou, "step": st.best_step,
                     "checkpoint": str(best) if st.best_step is not None and best.is_file() else None}}


def eval_task(cfg: DictConfig, run_dir: Path, dist: DistInfo, device: torch.device,
              record: dict[str, Any]) -> dict[str, Any]:

    pipe = setup_pipeline(cfg, dist, device)
    record["timings"].update(pipe.timings)
    record["params"] = count_parameters(pipe.model)
    record["checkpoint"] = _load_weights(cfg, pipe.model)
    return _evaluate_and_report(cfg, pipe, run_dir, dist, device, record)


def predict_task(cfg: DictConfig, run_dir: Path, dist: DistInfo, device: torch.device,
                 record: dict[str, Any]) -> dict[str, Any]:

    pipe = setup_pipeline(cfg, dist, device)
    record["timings"].update(pipe.timings)
    record["checkpoint"] = _load_weights(cfg, pipe.model)
    t0 = time.perf_counter()
    out = predict(cfg, pipe.model, pipe.val_ds, run_dir, dist, device)
    record["timings"]["predict_s"] = time.perf_counter() - t0
    return out


TASKS = {"train": train_task, "eval": eval_task, "predict": predict_task}
