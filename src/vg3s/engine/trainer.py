"""The training loop: AdamW + warm-up/cosine schedule, clipping, bf16, DDP, NaN policy, signals, resume.

Settings are the ``train`` node of the app config (``conf/config.yaml``); the paper / reference values
are AdamW, peak lr 2e-4 after 500 linear warm-up iterations from 1e-6, cosine to 0.1 x lr per iteration,
weight decay 0.01, gradient clipping at max-norm 35 (GaussianFormer-2 ``_base_/misc.py``).

Resumability: a checkpoint is written at batch boundaries with the step, the epoch, the batches done
in that epoch and every RNG state; evaluation runs inside ``fork_rng`` so it never shifts the training
RNG. Restarting from it therefore continues the exact sequence of batches, dropout masks and lifter
samples an uninterrupted run would have used (``num_workers=0``; with workers the augmentation seeds of
the interrupted epoch differ). Which checkpoint a run continues from (``resume=auto``, a run directory
and its lineage, or a file) is decided by :mod:`vg3s.engine.resume` on rank 0 and broadcast, so every
rank of a restarted ``torchrun`` group loads the same one.

No waiting in the step: a step's loss terms, gradient norm and NaN verdict stay on the device and are read
back every ``train.sync_every`` steps (:meth:`Trainer._flush`); a NaN / inf step's update is skipped on the
device by the fused AdamW kernel (``found_inf``), and ``train.nan_policy`` acts at the read-back.

Checkpoint policy (``train.*``): every ``ckpt_every`` steps (or epoch), every ``ckpt_every_minutes``, on
SIGINT / SIGTERM / SIGUSR1 / SIGUSR2 and at the end; the ``keep_last`` newest are kept, and ``best.pt``
follows the validation SSC mIoU (:class:`vg3s.engine.checkpoint.CheckpointDir`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from vg3s.data.labels import LabelSpec
from vg3s.engine.build import config_diff, resolved_yaml
from vg3s.engine.checkpoint import (
    CheckpointDir,
    CheckpointError,
    load_checkpoint,
    load_trainable_state,
    rng_state,
    set_rng_state,
    trainable_state_dict,
)
from vg3s.engine.data import train_loader
from vg3s.engine.distributed import DistInfo, all_reduce_sum, broadcast_object
from vg3s.engine.evaluate import autocast_for
from vg3s.engine.lr_schedule import build_scheduler
from vg3s.engine.model import ModelOutput, OccupancyModel, adamw, trainable_parameters
from vg3s.engine.resume import find_resume_point, refuse_fresh_start, require_resumable, write_lineage
from vg3s.errors import ContractError
from vg3s.fileio import remove_temporaries
from vg3s.interfaces import MultiViewBatch
from vg3s.occupancy.lifter import pixel_distribution_loss
from vg3s.occupancy.loss import OccupancyLoss
from vg3s.ops.checks import due, finite_checks

__all__ = ["Trainer", "Criterion", "NonFiniteLossError", "TrainState", "STOP_SIGNALS", "deliver_deferred_signals"]

log = logging.getLogger("vg3s")


class NonFiniteLossError(ContractError):
    """The loss or the gradient norm became NaN / inf with ``train.nan_policy=stop``."""


class Criterion(nn.Module):
    """Total loss = occupancy loss (lambda_CE * CE + lambda_Lov * Lovasz) + depth_weight * pixel depth loss.

    Occupancy loss: ``vg3s.occupancy.loss.OccupancyLoss`` on the splatted probabilities (reference
    GaussianFormer-2 OccupancyLoss: CE weight 10, Lovasz weight 1). Depth loss: the lifter's
    ``pixel_distribution_loss`` (reference PixelDistributionLoss, weight 1), only with a depth head.
    """

    def __init__(self, cfg: DictConfig, decoder_cfg: Any, grid, labels: LabelSpec) -> None:
        super().__init__()
        self.occ = OccupancyLoss(labels, ce_weight=float(cfg.ce_weight), lovasz_weight=float(cfg.lovasz_weight))
        self.depth_weight = float(decoder_cfg.depth_loss_weight)
        self.decoder_cfg = decoder_cfg
        self.grid, self.labels = grid, labels

    def forward(self, out: ModelOutput, batch: MultiViewBatch) -> dict[str, Tensor]:
        """The loss terms; the occupancy loss sees only the voxels inside ``batch.mask`` (when there is one)."""
        terms = dict(self.occ(out.probs, batch.scored_occupancy()))
        if out.depth_logits is not None and self.depth_weight > 0:
            depth = pixel_distribution_loss(out.depth_logits, batch.occupancy, batch.lidar2img[:, -1], self.grid,
                                            batch.image_size, self.labels, tuple(self.decoder_cfg.depth_range))
            terms["depth"] = depth
            terms["loss"] = terms["loss"] + self.depth_weight * depth
        return terms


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


#: signals that make training checkpoint and stop: Ctrl-C, ``kill`` / SLURM pre-emption, and the user signals
#: a scheduler sends before a time limit (``sbatch --signal=USR1@120``; submitit uses USR2)
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGUSR1", "SIGUSR2") if hasattr(signal, n))

#: (handler, signum) of stop signals whose earlier Python handler still has to run (see deliver_deferred_signals)
_DEFERRED: list[tuple[Any, int]] = []


def deliver_deferred_signals() -> None:
    """Call the Python handlers that were installed before training for the stop signals it caught.

    A launcher's own handler (submitit's requeue on USR2, for example) runs only after the checkpoint and
    ``metrics.json`` are written: the app calls this last, after its ``finally`` block.
    """
    while _DEFERRED:
        handler, signum = _DEFERRED.pop(0)
        handler(signum, None)


class _StopRequest:
    """Stop-signal handler: the first signal asks the loop to checkpoint and stop; a second one aborts.

    The same signal again within :attr:`repeat_s` seconds is the same request delivered twice, not a second
    one: SLURM signals every process of a job step, so under ``srun torchrun`` a worker gets SIGTERM from SLURM
    and again from torchrun, which forwards it.
    A Python handler that was installed before (not the default ones) is called later, once the run has
    saved its state (:func:`deliver_deferred_signals`).
    """

    repeat_s = 2.0

    def __init__(self) -> None:
        self.signum: int | None = None
        self._first_at = 0.0
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopRequest:
        for s in STOP_SIGNALS:
            with contextlib.suppress(ValueError):  # not the main thread: signals stay with the caller
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is not None:
            if signum == self.signum and time.monotonic() - self._first_at < self.repeat_s:
                return  # the same request, delivered twice
            raise KeyboardInterrupt
        self.signum, self._first_at = signum, time.monotonic()
        log.warning("received %s: saving a checkpoint after this step (in a process group: within train.sync_every "
                    "steps), then stopping (again to abort)", signal.Signals(signum).name)

    def __exit__(self, *exc: Any) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        prev = self._previous.get(self.signum) if self.signum is not None else None
        if callable(prev) and prev is not signal.default_int_handler:
            _DEFERRED.append((prev, self.signum))


class Trainer:
    """Trains an :class:`OccupancyModel` on ``train_ds``.

    Args:
        cfg: the full app config (uses ``train``, ``model.loss``, ``decoder``, ``seed``).
        model: the model on ``device``.
        train_ds: training dataset (``MultiViewBatch`` samples via ``vg3s.data.collate_batch``).
        run_dir: where checkpoints go (rank 0 writes).
        dist / device: from :func:`vg3s.engine.distributed.init_distributed`.
        writer: scalar writer on rank 0 (``None`` elsewhere).
        evaluate: ``evaluate(model) -> metrics`` called every ``train.eval_every`` steps / epoch; its
            ``ssc_miou`` chooses ``best.pt``.
    """

    def __init__(self, cfg: DictConfig, model: OccupancyModel, train_ds, run_dir: Path, dist: DistInfo,
                 device: torch.device, writer=None, evaluate=None) -> None:
        t = cfg.train
        self.cfg, self.tcfg = cfg, t
        self.model, self.dist, self.device = model, dist, device
        self.run_dir = Path(run_dir)
        self.ckpts = CheckpointDir(self.run_dir / "checkpoints", keep_last=t.keep_last)
        self.ckpt_path = self.ckpts.last
        self.writer, self.evaluate = writer, evaluate
        #: ``(step, metrics)`` of the latest evaluation during training (the final one reuses it at the last step)
        self.last_eval: tuple[int, dict[str, Any]] | None = None
        minutes = t.ckpt_every_minutes
        self.ckpt_every_s = None if minutes is None else 60.0 * float(minutes)
        self.check_every = int(cfg.kernels.check_finite_every)
        self.sync_every = int(t.sync_every)
        if t.compile:  # in place: the state dict keeps its keys, evaluation runs compiled too
            model.adapter.compile()
            model.decoder.compile()
        self.loader = train_loader(train_ds, batch_size=int(t.batch_size), seed=int(cfg.seed), dist=dist,
                                   num_workers=int(cfg.data.num_workers), pin_memory=device.type == "cuda")
        self.steps_per_epoch = len(self.loader)
        if self.steps_per_epoch == 0:
            raise ValueError("the training split is empty; check data settings")
        self.total_steps = int(t.max_steps) if t.max_steps is not None else int(t.epochs) * self.steps_per_epoch
        self.criterion = Criterion(cfg.model.loss, cfg.decoder, model.grid, model.labels)
        groups = trainable_parameters(model, float(t.get("vfm_lr_mult", 1.0)))
        for g in groups:
            g["lr"] = float(t.lr) * g.pop("lr_mult")
        self.params = [p for g in groups for p in g["params"]]
        if not self.params:
            raise ValueError("the model has no trainable parameters (adapter and decoder are empty?)")
        self.optimizer = adamw(groups, lr=float(t.lr), weight_decay=float(t.weight_decay))
        self._fused = bool(self.optimizer.defaults.get("fused"))
        self.scheduler = build_scheduler(self.optimizer, total_steps=self.total_steps,
                                         warmup_steps=int(t.warmup_iters), warmup_start_lr=float(t.warmup_start_lr),
                                         min_lr_ratio=float(t.min_lr_ratio))
        self.ddp = (DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                            find_unused_parameters=True) if dist.enabled else None)
        self.state = TrainState()
        self.step_times: list[float] = []
        self.data_wait_times: list[float] = []
        #: ``(step, lr, rng, row)`` of the steps queued since the last flush: ``row`` is :meth:`train_step`'s tensor,
        #: ``rng`` the RNG state the step started from (``nan_policy=stop`` checkpoints it; else ``None``)
        self._pending: list[tuple[int, float, dict[str, Any] | None, Tensor]] = []
        self._poisoned: Tensor | None = None  # the window's latest ``bad`` flag (nan_policy=stop carries it on)
        self.loss_keys: tuple[str, ...] = ()
        self.bar = tqdm(disable=True)
        self.last_good_ckpt: Path | None = None
        self._saved_step, self._saved_best_step = -1, None
        self._saved_at = time.monotonic()

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_payload(self, rng_per_rank: list[dict[str, Any]]) -> dict[str, Any]:
        return {"model": trainable_state_dict(self.model), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "progress": self.state.as_dict(),
                "rng": rng_per_rank[0], "rng_per_rank": rng_per_rank, "config": resolved_yaml(self.cfg)}

    def _gather_rng(self) -> list[dict[str, Any]]:
        """Every rank's RNG state (a collective: all ranks call it)."""
        if not self.dist.enabled:
            return [rng_state()]
        rngs: list[Any] = [None] * self.dist.world_size
        torch.distributed.all_gather_object(rngs, rng_state())
        return rngs

    def save(self) -> Path | None:
        """Write the step's checkpoint on rank 0 (durable; ``last.pt`` follows) with every rank's RNG state.

        All ranks call it and wait for the file; older checkpoints beyond ``train.keep_last`` are deleted
        once the new one is on disk.
        """
        path = None
        rngs = self._gather_rng()
        if self.dist.is_main:
            path = self.ckpts.save(self.state.step, self.checkpoint_payload(rngs))
            self.last_good_ckpt = self.ckpts.last
            log.info("checkpoint: %s (step %d)", path, self.state.step)
        self._saved_step, self._saved_best_step = self.state.step, self.state.best_step
        self._saved_at = time.monotonic()
        if self.dist.enabled:
            torch.distributed.barrier()
        return path

    def _note_best(self, metrics: dict[str, Any]) -> bool:
        """Is ``metrics["ssc_miou"]`` a new best? Updates the progress counters (saved in every checkpoint)."""
        value = float(metrics["ssc_miou"])
        best = self.state.best_ssc_miou
        if not math.isfinite(value) or (best is not None and value <= best):
            return False
        self.state.best_ssc_miou, self.state.best_step = value, self.state.step
        return True

    def _save_best(self) -> None:
        """``best.pt`` for the current weights: a link to this step's checkpoint if there is one, else a new file.

        A checkpoint of this step written before the evaluation is written again first: every checkpoint
        from the best step on must carry the best metric, which a resumed run compares its evaluations with.
        """
        if self._saved_step == self.state.step and self._saved_best_step != self.state.best_step:
            self.save()
        payload = None if self._saved_step == self.state.step else self.checkpoint_payload(self._gather_rng())
        if self.dist.is_main:
            path = self.ckpts.save_best(self.state.step, payload)
            log.info("best checkpoint: %s (step %d, val SSC mIoU %.2f)", path, self.state.step,
                     100 * self.state.best_ssc_miou)
        if self.dist.enabled:
            torch.distributed.barrier()

    def record_eval(self, metrics: dict[str, Any]) -> bool:
        """Note a validation result of the current weights (after :meth:`fit`); a new best writes ``best.pt``.

        All ranks call it with the same (all-reduced) metrics. Returns whether it was a new best.
        """
        if not self._note_best(metrics):
            return False
        self._save_best()
        return True

    def resume(self, path: str | Path, ckpt: dict[str, Any] | None = None) -> None:
        """Continue from a checkpoint written by :meth:`save` (model, optimizer, scheduler, progress, RNG).

        ``ckpt`` is the file's content when the caller has read it already.
        """
        ckpt = load_checkpoint(path) if ckpt is None else ckpt
        require_resumable(ckpt, path)
        load_trainable_state(self.model, ckpt["model"], source=f"checkpoint {path}",
                             config_diff=config_diff(ckpt.get("config"), self.cfg))
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        p = ckpt["progress"]
        best = p.get("best_ssc_miou")
        self.state = TrainState(int(p["step"]), int(p["epoch"]), int(p["batch_in_epoch"]), int(p["skipped_steps"]),
                                None if best is None else float(best),
                                None if p.get("best_step") is None else int(p["best_step"]))
        if self.state.batch_in_epoch >= self.steps_per_epoch:
            self.state.epoch, self.state.batch_in_epoch = self.state.epoch + 1, 0
        per_rank = ckpt.get("rng_per_rank") or [ckpt["rng"]]
        if len(per_rank) != self.dist.world_size:
            log.warning("checkpoint has RNG states of %d process(es), this run has %d: dropout and sampling "
                        "continue from rank 0's state, so the run will not match an uninterrupted one exactly",
                        len(per_rank), self.dist.world_size)
        set_rng_state(per_rank[self.dist.rank] if self.dist.rank < len(per_rank) else per_rank[0])
        log.info("rank %d resumed from %s at step %d (epoch %d, batch %d)", self.dist.rank, path, self.state.step,
                 self.state.epoch, self.state.batch_in_epoch)

    def _prepare_run_dir(self, spec: str | Path | None):
        """Rank 0: clean up after a killed run, choose the resume point, record the lineage.

        Returns the :class:`~vg3s.engine.resume.ResumePoint` or ``None`` (start from scratch).
        """
        stale = remove_temporaries(self.ckpts.path) + remove_temporaries(self.run_dir)
        if stale:
            log.warning("removed %d temporary file(s) left by a killed run: %s", len(stale),
                        ", ".join(p.name for p in stale))
        own = self.run_dir.resolve()
        if spec is None:
            refuse_fresh_start(self.run_dir)
            return None
        point, skipped = find_resume_point(spec, self.run_dir)
        aside = [path for path, _ in skipped if path.resolve().parent == self.ckpts.path.resolve() and path.exists()]
        for path in aside:  # never again: a later search must not pick a corrupt file
            log.warning("set aside as %s", self.ckpts.set_aside(path, "corrupt"))
        if point is not None and point.run_dir == own:  # later steps exist after resume=FILE of an earlier one
            for s, p in self.ckpts.steps():
                if s > point.step:
                    log.warning("%s is after the resume point (step %d): set aside as %s", p, point.step,
                                self.ckpts.set_aside(p, "superseded"))
                    aside.append(p)
        elif point is not None:
            if self.ckpts.steps():
                raise CheckpointError(f"run directory {self.run_dir} already holds checkpoints, but resume={spec} "
                                      f"continues {point.path}; use resume=auto to continue this directory, or "
                                      "choose another run_name / run_dir")
            write_lineage(self.run_dir, point)
        self.ckpts.relink_last(stale=bool(aside))
        return point

    def _start(self, spec: str | Path | None) -> None:
        """Choose where training starts (rank 0, broadcast: every rank loads the same checkpoint)."""
        point, error = None, None
        if self.dist.is_main:
            try:
                point = self._prepare_run_dir(spec)
            except Exception as e:  # noqa: BLE001 - re-raised below, after the other ranks heard of it
                error = e
        path, message = broadcast_object((str(point.path) if point else None,
                                          f"{type(error).__name__}: {error}" if error else None))
        if error is not None:
            raise error
        if message is not None:
            raise CheckpointError(f"rank 0 could not choose the checkpoint to resume from: {message}")
        if path is not None:
            self.resume(path, point.ckpt if point is not None else None)
        if self.writer is not None and hasattr(self.writer, "drop_after"):
            self.writer.drop_after(self.state.step)  # the steps after the checkpoint are trained again

    # ------------------------------------------------------------------ one step
    def _any_rank(self, *flags: bool) -> list[bool]:
        """Per flag: is it set on any rank (one all-reduce for all of them)."""
        if not self.dist.enabled:
            return [bool(f) for f in flags]
        votes = all_reduce_sum(torch.tensor([float(f) for f in flags]))
        return [bool(v > 0) for v in votes.tolist()]

    def train_step(self, batch: MultiViewBatch) -> Tensor:
        """Forward, backward, clip, optimizer + scheduler step, all queued on the device without waiting for it.

        Returns the step's row ``[loss terms (self.loss_keys)..., grad_norm, bad]`` as a device tensor; it is
        read back with the others of its window by :meth:`_flush`. ``bad`` (the loss or the gradient norm is
        not finite on some rank) is decided on the device too: the fused AdamW kernel skips the update when
        its ``found_inf`` is 1 (weights, moments and step count unchanged), as under ``torch.amp.GradScaler``.
        With ``train.nan_policy=stop`` every later step of the window is marked bad as well, so the weights
        stay those before the first bad step until the flush stops the run.
        """
        net = self.ddp or self.model
        if batch.occupancy.device.type == "cpu":  # on the host, before the copy: no device synchronisation
            self.criterion.occ.check_labels(batch.occupancy)
        batch = batch.to(self.device, non_blocking=True)  # from pinned memory on CUDA: the copy overlaps
        # the finiteness checks of the inputs cost host synchronisations: every kernels.check_finite_every steps
        with finite_checks(due(self.state.step, self.check_every)):
            with autocast_for(self.device, self.tcfg.precision):
                out = net(batch.images, batch.lidar2img)
            terms = self.criterion(out, batch)
        self.loss_keys = self.loss_keys or tuple(terms)
        self.optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()  # also when it is NaN: every rank of a process group must join the all-reduce
        clip = self.tcfg.grad_clip
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, float(clip) if clip else float("inf"))
        bad = (~(torch.isfinite(terms["loss"].detach()) & torch.isfinite(grad_norm))).float()
        bad = all_reduce_sum(bad.reshape(1)).clamp(max=1).reshape(())  # every rank skips the same steps
        if self.tcfg.nan_policy == "stop" and self._poisoned is not None:
            bad = torch.maximum(bad, self._poisoned)
        self._poisoned = bad
        if self._fused:
            self.optimizer.found_inf = bad
            self.optimizer.step()
        elif not bool(bad):  # an optimizer without the fused kernel (a device / dtype it lacks): decided on the host
            self.optimizer.step()
        self.scheduler.step()  # a skipped step still advances the schedule
        return torch.stack([terms[k].detach().float() for k in self.loss_keys] + [grad_norm.float(), bad])

    def _flush(self, policy: bool = True) -> None:
        """Read back the rows of the steps queued since the last flush (one host synchronisation), record and log
        them, and apply ``train.nan_policy`` to a bad one (``policy=False``: only drop it)."""
        if not self._pending:
            return
        rows = torch.stack([row for *_, row in self._pending]).tolist()
        pending, self._pending, self._poisoned = self._pending, [], None
        for (step, lr, rng, _), (*values, grad_norm, bad) in zip(pending, rows, strict=True):
            terms = dict(zip(self.loss_keys, values, strict=True))
            if bad:
                if policy:
                    self._non_finite(step, terms["loss"], grad_norm, rng)
                continue
            vals = terms | {"grad_norm": grad_norm}
            for k, v in vals.items():
                self.state.history.setdefault(k, []).append(v)
            if self.writer is not None and ((step + 1) % max(1, int(self.tcfg.log_every)) == 0 or step == 0):
                self.writer.add(step + 1, {f"train/{k}": v for k, v in vals.items()} | {"train/lr": lr})
                log.info("step %d/%d loss %.4f lr %.3e", step + 1, self.total_steps, vals["loss"], lr)
            self.bar.set_postfix(loss=f"{vals['loss']:.4f}", lr=f"{lr:.2e}", refresh=False)

    def _non_finite(self, step: int, loss: float, grad_norm: float, rng: dict[str, Any] | None) -> None:
        """Step ``step`` (0-based) had a NaN / inf loss or gradient norm; its update was not applied.

        ``nan_policy=stop``: the counters, the schedule and the RNG go back to where the step started (``rng``), so
        the checkpoint is the one a run stopped just before it would have written."""
        what = f"loss={loss}" if not math.isfinite(loss) else f"gradient norm={grad_norm}"
        if self.tcfg.nan_policy == "skip":
            self.state.skipped_steps += 1
            log.warning("step %d: non-finite %s, update skipped (%d skipped so far; train.nan_policy=skip)",
                        step, what, self.state.skipped_steps)
            return
        # no update applied from this step on: rewind the counters and the schedule to the weights' step
        later = self.state.step - step
        self.state.step, self.state.batch_in_epoch = step, self.state.batch_in_epoch - later
        self.scheduler.last_epoch = step - 1
        self.scheduler.step()
        if rng is not None:
            set_rng_state(rng)
        seen = (f" (read back {later} step(s) later: the loss is read every train.sync_every steps, and no update "
                "was applied after it)") if later > 1 else ""
        path = self.save()
        where = path or self.ckpt_path
        raise NonFiniteLossError(
            f"non-finite {what} at step {step}{seen}; training stopped. The last good checkpoint is "
            f"{where} (step {step}). Resume with resume={where} and a lower train.lr, "
            "train.precision=float32, or train.nan_policy=skip to skip such steps")

    # ------------------------------------------------------------------ loop
    def fit(self, resume: str | Path | None = None) -> str:
        """Train to ``total_steps``; returns ``"ok"`` or ``"interrupted"`` (signal / ``train.stop_after``).

        ``resume``: ``None`` (start from scratch; refused when the run directory already has checkpoints),
        ``"auto"`` (the newest usable checkpoint of this run directory and the runs it continues, else from
        scratch), a run directory (the same search from there) or a checkpoint file.
        """
        self._start(resume)
        self.bar = tqdm(total=self.total_steps, initial=self.state.step, disable=not self.dist.is_main,
                        desc="train", unit="step", dynamic_ncols=True, mininterval=1.0)
        self.model.train()
        self._saved_at = time.monotonic()
        status = "ok"
        try:
            with _StopRequest() as stop:
                while status == "ok" and self.state.step < self.total_steps:
                    status = self._epoch(stop)
        except BaseException:
            # a failed single process still records the steps it queued (curves, log); a group may be broken
            if not self.dist.enabled:
                with contextlib.suppress(Exception):
                    self._flush(policy=False)
            raise
        finally:
            self.bar.close()
        if self._saved_step != self.state.step:
            self.save()
        if status == "interrupted":
            log.warning("stopped at step %d; continue with resume=auto (same run_name / run_dir) or resume=%s",
                        self.state.step, self.run_dir)
        return status

    def _epoch(self, stop: _StopRequest) -> str:
        """The rest of the current epoch (all of it unless resumed mid-epoch)."""
        t = self.tcfg
        self.loader.sampler.set_epoch(self.state.epoch, self.state.batch_in_epoch * int(t.batch_size))
        if hasattr(self.loader.dataset, "set_epoch"):  # the augmentation draw of this epoch
            self.loader.dataset.set_epoch(self.state.epoch)
        batches = iter(self.loader)
        while True:
            t0 = time.perf_counter()
            batch = next(batches, None)  # the time the step waits for its data (loading, or the workers)
            if batch is None:
                break
            self.data_wait_times.append(time.perf_counter() - t0)
            self._step(batch)
            if self._after_step(stop):
                return "interrupted"
            if self.state.step >= self.total_steps:
                return "ok"
        self.state.epoch, self.state.batch_in_epoch = self.state.epoch + 1, 0
        improved = not t.eval_every and self.state.step < self.total_steps and self._eval()
        if not t.ckpt_every:
            self.save()
        if improved:
            self._save_best()
        return "ok"

    def _step(self, batch: MultiViewBatch) -> None:
        """Queue one training step (its values are read back at the next flush)."""
        t0 = time.perf_counter()
        lr = self.optimizer.param_groups[0]["lr"]  # the rate this step uses
        rng = rng_state() if self.tcfg.nan_policy == "stop" else None  # host-side copies: no synchronisation
        self._pending.append((self.state.step, lr, rng, self.train_step(batch)))
        self.state.step += 1
        self.state.batch_in_epoch += 1
        self.step_times.append(time.perf_counter() - t0)
        self.bar.update(1)

    def _after_step(self, stop: _StopRequest) -> bool:
        """Flush, periodic evaluation and checkpoints after a step; returns whether to stop (agreed by all ranks).

        The values come back to the host (a synchronisation: :meth:`_flush`) at the scheduled points only: the
        first step, every ``train.sync_every`` steps, before an evaluation or a checkpoint, at the end of an
        epoch and of training, and at ``train.stop_after``. A stop signal or an overdue timed checkpoint acts at
        once in a single process; a process group agrees on them at the scheduled points (one all-reduce). The
        evaluation comes before the checkpoint so that the checkpoint of the same step carries the best metric
        so far (a resumed run compares its evaluations with it).
        """
        t, step = self.tcfg, self.state.step
        stop_after = t.get("stop_after")
        stop_after_now = stop_after is not None and step >= stop_after
        eval_now = bool(t.eval_every) and step % int(t.eval_every) == 0
        ckpt_now = bool(t.ckpt_every) and step % int(t.ckpt_every) == 0
        scheduled = (eval_now or ckpt_now or stop_after_now or len(self.step_times) == 1
                     or step % self.sync_every == 0 or step >= self.total_steps
                     or self.state.batch_in_epoch >= self.steps_per_epoch)
        asked = stop.signum is not None or stop_after_now
        overdue = self.ckpt_every_s is not None and time.monotonic() - self._saved_at >= self.ckpt_every_s
        if not scheduled and (self.dist.enabled or not (asked or overdue)):
            return False
        t0 = time.perf_counter()
        self._flush()
        self.step_times[-1] += time.perf_counter() - t0  # the wait for the queued steps is training time
        asked, overdue = self._any_rank(asked, overdue)
        improved = eval_now and self._eval()
        if overdue or ckpt_now:
            self.save()
        if improved:
            self._save_best()
        return asked

    def _eval(self) -> bool:
        """Evaluate on the validation split; returns whether the SSC mIoU is a new best (noted in the state)."""
        if self.evaluate is None:
            return False
        step = self.state.step
        m = self.evaluate(self.model)
        self.last_eval = (step, m)
        log.info("step %d: val SC IoU %.2f, SSC mIoU %.2f", step, 100 * m["sc_iou"], 100 * m["ssc_miou"])
        if self.writer is not None:
            self.writer.add(step, {"val/sc_iou": m["sc_iou"], "val/ssc_miou": m["ssc_miou"]})
        return self._note_best(m)
