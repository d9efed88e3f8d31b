"""The training loop: AdamW + warm-up/cosine schedule, clipping, bf16, DDP, NaN policy, signals, resume.

Settings are the ``train`` node of the app config (``conf/config.yaml``); the paper / reference values
are AdamW, peak lr 2e-4 after 500 linear warm-up iterations from 1e-6, cosine to 0.1 x lr per iteration,
weight decay 0.01, gradient clipping at max-norm 35 (GaussianFormer-2 ``_base_/misc.py``).

Resumability: a checkpoint is written at batch boundaries with the step, the epoch, the batches done
in that epoch and every RNG state; evaluation runs inside ``fork_rng`` so it never shifts the training
RNG. Restarting from it therefore continues the exact sequence of batches, dropout masks and lifter
samples an uninterrupted run would have used, with or without loader workers: the augmentation of a sample
is drawn from ``(seed, epoch, index)``, so only the workers' own seeds of the interrupted epoch differ (a
dataset that drew from those would not repeat). Which checkpoint a run continues from (``resume=auto``, a run directory
and its lineage, or a file) is decided by :mod:`vg3s.engine.resume` on rank 0 and broadcast, so every
rank of a restarted ``torchrun`` group loads the same one.

No waiting in the step: a step's loss terms, gradient norm and NaN verdict stay on the device and are read
back every ``train.sync_every`` steps (:meth:`Trainer._flush`); a NaN / inf step's update is skipped on the
device by the fused AdamW kernel (``found_inf``), and ``train.nan_policy`` acts at the read-back.

Checkpoint policy (``train.*``): every ``ckpt_every`` steps (or epoch), every ``ckpt_every_minutes``, on
SIGINT / SIGTERM / SIGUSR1 / SIGUSR2 (:mod:`vg3s.engine.signals`) and at the end; the ``keep_last`` newest are
kept, and ``best.pt`` follows the validation SSC mIoU (:class:`vg3s.engine.checkpoint.RunCheckpoints`). The loss
is :class:`vg3s.occupancy.loss.Criterion`, the schedule :func:`vg3s.training.schedule.build_scheduler`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from vg3s.engine.checkpoint import CheckpointDir, RunCheckpoints, TrainState, rng_state, set_rng_state
from vg3s.engine.configs import TrainConfig
from vg3s.engine.data import train_loader, vfm_in_workers
from vg3s.engine.distributed import DistInfo, all_reduce_sum
from vg3s.engine.evaluate import autocast_for
from vg3s.engine.model import OccupancyModel, adamw, trainable_parameters
from vg3s.engine.resume import agree_on_resume_point
from vg3s.engine.signals import STOP_SIGNALS, StopRequest, deliver_deferred_signals
from vg3s.errors import ContractError
from vg3s.interfaces import MultiViewBatch
from vg3s.occupancy.loss import Criterion
from vg3s.ops.checks import due, finite_checks
from vg3s.registry.schema import structured
from vg3s.training.schedule import build_scheduler

# Criterion, TrainState and the signal names are re-exported: their home was this module
__all__ = ["Trainer", "Criterion", "NonFiniteLossError", "TrainState", "STOP_SIGNALS", "deliver_deferred_signals"]

log = logging.getLogger("vg3s")


class NonFiniteLossError(ContractError):
    """The loss or the gradient norm became NaN / inf with ``train.nan_policy=stop``."""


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
        t = structured(TrainConfig, cfg.train, "train")  # typed: the schema's values, no second defaults
        self.cfg, self.tcfg = cfg, t
        self.model, self.dist, self.device = model, dist, device
        self.run_dir = Path(run_dir)
        self.ckpts = CheckpointDir(self.run_dir / "checkpoints", keep_last=t.keep_last)
        self.writer, self.evaluate = writer, evaluate
        #: ``(step, metrics)`` of the latest evaluation during training (the final one reuses it at the last step)
        self.last_eval: tuple[int, dict[str, Any]] | None = None
        self.ckpt_every_s = None if t.ckpt_every_minutes is None else 60.0 * t.ckpt_every_minutes
        self.check_every = int(cfg.kernels.check_finite_every)
        self.sync_every = t.sync_every
        if t.compile:  # in place: the state dict keeps its keys, evaluation runs compiled too
            model.adapter.compile()
            model.decoder.compile()
        #: whether the loader's workers run the frozen VFM (``train.vfm_in_workers``)
        self.vfm_in_workers = vfm_in_workers(t.vfm_in_workers, model.vfm, device, dist)
        self.loader = train_loader(train_ds, batch_size=t.batch_size, seed=int(cfg.seed), dist=dist,
                                   num_workers=int(cfg.data.num_workers), pin_memory=device.type == "cuda",
                                   vfm=model.vfm if self.vfm_in_workers else None, precision=t.precision)
        self.steps_per_epoch = len(self.loader)
        if self.steps_per_epoch == 0:
            raise ValueError("the training split is empty; check data settings")
        self.total_steps = t.max_steps if t.max_steps is not None else t.epochs * self.steps_per_epoch
        self.criterion = Criterion(cfg.model.loss, cfg.decoder, model.grid, model.labels)
        self._build_optimizer(t)
        self.ddp = (DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                            find_unused_parameters=True) if dist.enabled else None)
        self.state = TrainState()
        self.checkpoints = RunCheckpoints(self.ckpts, cfg, model, self.optimizer, self.scheduler, dist)
        self.step_times: list[float] = []
        self.data_wait_times: list[float] = []
        #: ``(step, lr, rng, row)`` of the steps queued since the last flush: ``row`` is :meth:`train_step`'s tensor,
        #: ``rng`` the RNG state the step started from (``nan_policy=stop`` checkpoints it; else ``None``)
        self._pending: list[tuple[int, float, dict[str, Any] | None, Tensor]] = []
        self._poisoned: Tensor | None = None  # the window's latest ``bad`` flag (nan_policy=stop carries it on)
        self.loss_keys: tuple[str, ...] = ()
        self.bar = tqdm(disable=True)

    def _build_optimizer(self, t: TrainConfig) -> None:
        """Fused AdamW over the trainable parameters (a trainable VFM at ``vfm_lr_mult`` x lr) and its schedule."""
        groups = trainable_parameters(self.model, t.vfm_lr_mult)
        for g in groups:
            g["lr"] = t.lr * g.pop("lr_mult")
        self.params = [p for g in groups for p in g["params"]]
        if not self.params:
            raise ValueError("the model has no trainable parameters (adapter and decoder are empty?)")
        self.optimizer = adamw(groups, lr=t.lr, weight_decay=t.weight_decay)
        self._fused = bool(self.optimizer.defaults.get("fused"))
        self.scheduler = build_scheduler(self.optimizer, total_steps=self.total_steps, warmup_steps=t.warmup_iters,
                                         warmup_start_lr=t.warmup_start_lr, min_lr_ratio=t.min_lr_ratio)

    # ------------------------------------------------------------------ checkpoints (vg3s.engine.checkpoint)
    @property
    def last_good_ckpt(self) -> Path | None:
        """The newest checkpoint this run wrote (rank 0), ``None`` before the first."""
        return self.checkpoints.last_good

    def save(self) -> Path | None:
        """Write the current step's checkpoint (all ranks call it; rank 0 writes): :meth:`RunCheckpoints.save`."""
        return self.checkpoints.save(self.state)

    def record_eval(self, metrics: dict[str, Any]) -> bool:
        """Note a validation result of the current weights (after :meth:`fit`); a new best writes ``best.pt``.

        All ranks call it with the same (all-reduced) metrics. Returns whether it was a new best.
        """
        if not self.state.note_best(metrics):
            return False
        self.checkpoints.save_best(self.state)
        return True

    def resume(self, path: str | Path, ckpt: dict[str, Any] | None = None) -> None:
        """Continue from a checkpoint written by :meth:`save` (model, optimizer, scheduler, progress, RNG).

        ``ckpt`` is the file's content when the caller has read it already.
        """
        self.state = self.checkpoints.resume(path, ckpt, self.steps_per_epoch)

    def _start(self, spec: str | Path | None) -> None:
        """Choose where training starts (rank 0, broadcast: every rank loads the same checkpoint)."""
        path, ckpt = agree_on_resume_point(self.run_dir, self.ckpts, spec, self.dist)
        if path is not None:
            self.resume(path, ckpt)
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
                out = net(batch.images, batch.lidar2img, batch.tokens)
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
            if self.writer is not None and ((step + 1) % self.tcfg.log_every == 0 or step == 0):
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
        where = path or self.ckpts.last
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
        self.checkpoints.saved_at = time.monotonic()
        status = "ok"
        try:
            with StopRequest() as stop:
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
        if self.checkpoints.saved_step != self.state.step:
            self.save()
        if status == "interrupted":
            log.warning("stopped at step %d; continue with resume=auto (same run_name / run_dir) or resume=%s",
                        self.state.step, self.run_dir)
        return status

    def _epoch(self, stop: StopRequest) -> str:
        """The rest of the current epoch (all of it unless resumed mid-epoch)."""
        t = self.tcfg
        self.loader.sampler.set_epoch(self.state.epoch, self.state.batch_in_epoch * t.batch_size)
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
            self.checkpoints.save_best(self.state)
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

    def _after_step(self, stop: StopRequest) -> bool:
        """Flush, periodic evaluation and checkpoints after a step; returns whether to stop (agreed by all ranks).

        The values come back to the host (a synchronisation: :meth:`_flush`) at the scheduled points only: the
        first step, every ``train.sync_every`` steps, before an evaluation or a checkpoint, at the end of an
        epoch and of training, and at ``train.stop_after``. A stop signal or an overdue timed checkpoint acts at
        once in a single process; a process group agrees on them at the scheduled points (one all-reduce). The
        evaluation comes before the checkpoint so that the checkpoint of the same step carries the best metric
        so far (a resumed run compares its evaluations with it).
        """
        t, step = self.tcfg, self.state.step
        stop_after_now = t.stop_after is not None and step >= t.stop_after
        eval_now = bool(t.eval_every) and step % t.eval_every == 0
        ckpt_now = bool(t.ckpt_every) and step % t.ckpt_every == 0
        scheduled = (eval_now or ckpt_now or stop_after_now or len(self.step_times) == 1
                     or step % self.sync_every == 0 or step >= self.total_steps
                     or self.state.batch_in_epoch >= self.steps_per_epoch)
        asked = stop.signum is not None or stop_after_now
        overdue = (self.ckpt_every_s is not None
                   and time.monotonic() - self.checkpoints.saved_at >= self.ckpt_every_s)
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
            self.checkpoints.save_best(self.state)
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
        return self.state.note_best(m)
