"""Training checkpoints: their layout, the trainable part of the model, and a run's checkpoint / best policy.

A checkpoint is a :mod:`vg3s.training.checkpoint` file (durable, CRC-checked, weights-only). Frozen VFM weights
are *not* stored (they come from the VFM's own ``weights`` file), which keeps a demo checkpoint small and a
paper one free of the 1B-parameter backbone.

Layout::

    {"format": "vg3s-checkpoint", "version": 1,
     "model": {name: tensor}           # trainable modules only (see trainable_state_dict)
     "optimizer": ..., "scheduler": ...,  # torch state dicts (absent in weights-only exports)
     "progress": {"step": int, "epoch": int, "batch_in_epoch": int, "skipped_steps": int,
                  "best_ssc_miou": float | None, "best_step": int | None},
     "rng": {"torch": ByteTensor, "cuda": [ByteTensor], "numpy": {...}, "python": [...]},
     "rng_per_rank": [rng, ...],       # every rank's, in rank order ("rng" is rank 0's)
     "config": str}                    # resolved YAML of the run, for mismatch messages

:class:`RunCheckpoints` writes them for the trainer: the step checkpoints with every rank's RNG state, and
``best.pt``, which follows the validation SSC mIoU.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from torch import Tensor, nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LRScheduler

from vg3s.engine.build import config_diff, resolved_yaml
from vg3s.engine.distributed import DistInfo
from vg3s.engine.resume import require_resumable
from vg3s.errors import CheckpointError
from vg3s.training.checkpoint import (
    FORMAT,
    PAUSE_ENV,
    VERSION,
    CheckpointDir,
    load_checkpoint,
    resolve_checkpoint_path,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from vg3s.vfm.loading import diff_state

__all__ = ["CheckpointDir", "CheckpointError", "save_checkpoint", "load_checkpoint", "resolve_checkpoint_path",
           "trainable_state_dict", "load_trainable_state", "rng_state", "set_rng_state", "PAUSE_ENV", "FORMAT",
           "VERSION", "TrainState", "RunCheckpoints"]

log = logging.getLogger("vg3s")  # the training log's own lines (checkpoint written, resumed from)


# --------------------------------------------------------------------------- model state
def _frozen_prefixes(model: nn.Module) -> list[str]:
    """Names of sub-modules that declare ``frozen = True`` (the VFM contract)."""
    return [name + "." for name, m in model.named_modules() if name and getattr(m, "frozen", False) is True]


def trainable_state_dict(model: nn.Module) -> dict[str, Tensor]:
    """``model.state_dict()`` without the entries of frozen sub-modules (``module.frozen is True``).

    Buffers of trainable modules (e.g. BatchNorm statistics) are kept: they change in training.
    """
    frozen = _frozen_prefixes(model)
    return {k: v.detach().cpu() for k, v in model.state_dict().items() if not any(k.startswith(p) for p in frozen)}


def load_trainable_state(model: nn.Module, state: dict[str, Tensor], *, source: str = "checkpoint",
                         config_diff: list[str] | None = None) -> None:
    """Load ``state`` into the trainable part of ``model``; list every mismatched key on failure.

    Raises:
        CheckpointError: with the missing keys, unexpected keys and shape mismatches (and the config
            differences when ``config_diff`` is given), when the checkpoint belongs to another model.
    """
    diff = diff_state(trainable_state_dict(model), state)
    if diff:
        changed = "".join(f"\n    {c}" for c in config_diff or [])
        raise CheckpointError(f"{source} does not match this model configuration:{diff.report()}"
                              + (f"\n  config differences (checkpoint -> now):{changed}" if changed else "")
                              + "\nuse the same +vfm / +adapter / decoder / model settings as the run that wrote it")
    model.load_state_dict(state, strict=False)


# --------------------------------------------------------------------------- a run's checkpoints
@dataclass
class TrainState:
    """Progress counters saved in every checkpoint."""

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    skipped_steps: int = 0
    best_ssc_miou: float | None = None  # best validation SSC mIoU so far (best.pt) and its step
    best_step: int | None = None
    history: dict[str, list[float]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"step": self.step, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
                "skipped_steps": self.skipped_steps, "best_ssc_miou": self.best_ssc_miou, "best_step": self.best_step}

    @classmethod
    def from_dict(cls, p: dict[str, Any]) -> TrainState:
        """The counters of a checkpoint's ``progress`` entry (:meth:`as_dict`; no history)."""
        best = p.get("best_ssc_miou")
        return cls(int(p["step"]), int(p["epoch"]), int(p["batch_in_epoch"]), int(p["skipped_steps"]),
                   None if best is None else float(best), None if p.get("best_step") is None else int(p["best_step"]))

    def note_best(self, metrics: dict[str, Any]) -> bool:
        """Is ``metrics["ssc_miou"]`` a new best? Then it is noted with the current step."""
        value = float(metrics["ssc_miou"])
        if not math.isfinite(value) or (self.best_ssc_miou is not None and value <= self.best_ssc_miou):
            return False
        self.best_ssc_miou, self.best_step = value, self.step
        return True


class RunCheckpoints:
    """What a training run saves, where, and how it continues from it.

    Args:
        ckpts: the run's ``checkpoints/`` folder.
        cfg: the run's config (its resolved YAML goes into every checkpoint).
        model / optimizer / scheduler: what a checkpoint saves and restores besides the counters and RNG states.
        dist: the process group; every rank calls :meth:`save` and :meth:`save_best` (they gather the RNG states
            and wait for the file), rank 0 writes.
    """

    def __init__(self, ckpts: CheckpointDir, cfg: DictConfig, model: nn.Module, optimizer: Optimizer,
                 scheduler: LRScheduler, dist: DistInfo) -> None:
        self.dir, self.cfg, self.model, self.dist = ckpts, cfg, model, dist
        self.optimizer, self.scheduler = optimizer, scheduler
        self.last_good: Path | None = None  # the newest checkpoint written by this run (rank 0)
        self.saved_step, self._saved_best_step = -1, None
        self.saved_at = time.monotonic()

    def payload(self, state: TrainState, rng_per_rank: list[dict[str, Any]]) -> dict[str, Any]:
        return {"model": trainable_state_dict(self.model), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "progress": state.as_dict(),
                "rng": rng_per_rank[0], "rng_per_rank": rng_per_rank, "config": resolved_yaml(self.cfg)}

    def _gather_rng(self) -> list[dict[str, Any]]:
        """Every rank's RNG state (a collective: all ranks call it)."""
        if not self.dist.enabled:
            return [rng_state()]
        rngs: list[Any] = [None] * self.dist.world_size
        torch.distributed.all_gather_object(rngs, rng_state())
        return rngs

    def save(self, state: TrainState) -> Path | None:
        """Write the checkpoint of ``state.step`` on rank 0 (durable; ``last.pt`` follows) with every rank's RNG
        state; older checkpoints beyond ``train.keep_last`` are deleted once the new one is on disk."""
        path = None
        rngs = self._gather_rng()
        if self.dist.is_main:
            path = self.dir.save(state.step, self.payload(state, rngs))
            self.last_good = self.dir.last
            log.info("checkpoint: %s (step %d)", path, state.step)
        self.saved_step, self._saved_best_step = state.step, state.best_step
        self.saved_at = time.monotonic()
        if self.dist.enabled:
            torch.distributed.barrier()
        return path

    def save_best(self, state: TrainState) -> None:
        """``best.pt`` for the current weights: a link to this step's checkpoint if there is one, else a new file.

        A checkpoint of this step written before the evaluation is written again first: every checkpoint
        from the best step on must carry the best metric, which a resumed run compares its evaluations with.
        """
        if self.saved_step == state.step and self._saved_best_step != state.best_step:
            self.save(state)
        payload = None if self.saved_step == state.step else self.payload(state, self._gather_rng())
        if self.dist.is_main:
            path = self.dir.save_best(state.step, payload)
            log.info("best checkpoint: %s (step %d, val SSC mIoU %.2f)", path, state.step, 100 * state.best_ssc_miou)
        if self.dist.enabled:
            torch.distributed.barrier()

    def resume(self, path: str | Path, ckpt: dict[str, Any] | None, steps_per_epoch: int) -> TrainState:
        """Restore the model, optimizer, scheduler and this rank's RNG from a checkpoint written by :meth:`save`;
        returns its counters. ``ckpt`` is the file's content when the caller has read it already."""
        ckpt = load_checkpoint(path) if ckpt is None else ckpt
        require_resumable(ckpt, path)
        load_trainable_state(self.model, ckpt["model"], source=f"checkpoint {path}",
                             config_diff=config_diff(ckpt.get("config"), self.cfg))
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        state = TrainState.from_dict(ckpt["progress"])
        if state.batch_in_epoch >= steps_per_epoch:
            state.epoch, state.batch_in_epoch = state.epoch + 1, 0
        rank = self.dist.rank
        per_rank = ckpt.get("rng_per_rank") or [ckpt["rng"]]
        if len(per_rank) != self.dist.world_size:
            log.warning("checkpoint has RNG states of %d process(es), this run has %d: dropout and sampling "
                        "continue from rank 0's state, so the run will not match an uninterrupted one exactly",
                        len(per_rank), self.dist.world_size)
        set_rng_state(per_rank[rank] if rank < len(per_rank) else per_rank[0])
        log.info("rank %d resumed from %s at step %d (epoch %d, batch %d)", rank, path, state.step, state.epoch,
                 state.batch_in_epoch)
        return state
