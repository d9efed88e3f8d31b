"""The pretraining loop: a small VFM + light heads trained on a cached pool of synthetic views.

Optimisation follows VGGT's training config (``training/config/*.yaml``): AdamW (weight decay
0.05), a linear warm-up over the first 5 % of the steps then a cosine decay to ~0, gradient
clipping at norm 1.0 and bf16 autocast with float32 master weights. Every source of randomness is
a function of ``(seed, step)`` -- the sample order is a per-epoch permutation drawn from
``rng([seed, epoch])``, the photometric distortion from ``rng([seed, step])`` and the heads'
initialisation from ``torch.manual_seed(seed)`` -- so a resumed run continues exactly as an
uninterrupted one would.

The schedule is :func:`vg3s.training.schedule.vggt_scheduler`. The run directory ``out`` receives
``checkpoint.pt`` (backbone + heads + optimizer + schedule + step + loss history, a
:mod:`vg3s.training.checkpoint` file written durably every ``ckpt_every`` steps, at the end and on Ctrl-C), ``run.json``
(the config, seeds, losses and timings) and, at the end, the exported backbone (see
:mod:`vg3s.vfm.pretrain.export`).
"""

from __future__ import annotations

import importlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from vg3s.data.transforms import photometric_distortion
from vg3s.errors import CheckpointError
from vg3s.fileio import atomic_write_text
from vg3s.interfaces import VFM
from vg3s.training.checkpoint import load_checkpoint, save_checkpoint
from vg3s.training.schedule import vggt_scheduler
from vg3s.vfm.pretrain.data import PoolSpec, ensure_pool, load_pool, point_maps, pose_encoding, temporal_targets
from vg3s.vfm.pretrain.export import export_backbone
from vg3s.vfm.pretrain.registry import make_objective
from vg3s.weights import RANDOM

__all__ = ["FAMILIES", "DEFAULT_OBJECTIVE", "RESUMABLE_CHANGES", "BATCH_KEYS", "PretrainConfig", "PretrainResult",
           "build_backbone", "make_batch", "pretrain"]

#: families that can be pretrained -> dotted path of their builder
FAMILIES = {"vggt": "vg3s.vfm.vggt:build_vggt", "dggt": "vg3s.vfm.dggt:build_dggt", "dvgt": "vg3s.vfm.dvgt:build_dvgt",
            "dinov2": "vg3s.vfm.dinov2:build_dinov2", "dinov3": "vg3s.vfm.dinov3:build_dinov3"}
#: each family's own kind of training: 3D-supervised (VGGT, DGGT), 3D-supervised over frames (DVGT), self-supervised
#: (DINOv2, DINOv3); ``supervised-2d`` is a control any family can be trained with on request
DEFAULT_OBJECTIVE = {"vggt": "geometry", "dggt": "geometry", "dvgt": "ego-geometry", "dinov2": "dinov2-ssl",
                     "dinov3": "dinov3-ssl"}
#: run-directory settings that may change between the pieces of one resumed run
RESUMABLE_CHANGES = ("out", "cache_dir", "ckpt_every", "log_every")
#: the format tag of ``checkpoint.pt`` (:mod:`vg3s.training.checkpoint`)
CHECKPOINT_FORMAT = "vg3s-pretrain-checkpoint"


@dataclass
class PretrainConfig:
    """Settings of one pretraining run (the CLI flags of ``python -m vg3s pretrain``)."""

    family: str = "vggt"
    variant: str = "tiny"
    objective: str | None = None  # None: DEFAULT_OBJECTIVE[family]
    steps: int = 1000
    batch_size: int = 2
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup: float = 0.05  # fraction of steps
    grad_clip: float = 1.0
    grad_weight: float = 0.0  # geometry objective: weight of the confidence-weighted gradient term
    window: int = 2  # ego-geometry objective: consecutive key frames per sample (DVGT's T)
    precision: str = "float32"  # float32 | bfloat16 (autocast; slower than float32 at the tiny widths on CPU)
    photometric: bool = True
    seed: int = 0
    out: str = "pretrain-out"
    cache_dir: str = "~/.cache/vg3s/pretrain"
    ckpt_every: int = 100
    log_every: int = 10
    pool: PoolSpec = field(default_factory=PoolSpec)

    def __post_init__(self) -> None:
        errors = []
        if self.family not in FAMILIES:
            errors.append(f"--vfm must be one of {', '.join(FAMILIES)}, got {self.family!r}")
        if self.objective is None and self.family in DEFAULT_OBJECTIVE:
            self.objective = DEFAULT_OBJECTIVE[self.family]
        for name in ("steps", "batch_size", "ckpt_every", "log_every"):
            if int(getattr(self, name)) < 1:
                errors.append(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0 or not math.isfinite(self.lr):
            errors.append(f"--lr must be a positive number, got {self.lr}")
        if self.precision not in ("bfloat16", "float32"):
            errors.append(f"--precision must be bfloat16 or float32, got {self.precision!r}")
        if errors:
            raise ValueError("invalid pretraining settings:\n  - " + "\n  - ".join(errors))


@dataclass
class PretrainResult:
    """What a finished run produced: the exported backbone, the loss history and timings."""

    out: Path
    backbone: Path
    steps: int
    history: list[dict[str, float]]
    wall_s: float
    labels_used: bool


def build_backbone(family: str, variant: str, precision: str = "float32") -> VFM:
    """A trainable, randomly initialised VFM of ``family`` / ``variant`` (``weights="random"``: on purpose)."""
    module, fn = FAMILIES[family].split(":")
    return getattr(importlib.import_module(module), fn)(variant=variant, weights=RANDOM, frozen=False,
                                                        compute_dtype=precision)


#: every batch entry :func:`make_batch` can build (an objective asks for a subset: ``Objective.batch_keys``)
BATCH_KEYS = ("images", "depth", "valid", "labels", "points", "pose", "ego_points", "ego_pose")


def make_batch(pool: dict[str, np.ndarray], idx: np.ndarray, image_size: tuple[int, int],
               rng: np.random.Generator | None, keys: tuple[str, ...] = BATCH_KEYS, frames: int = 1
               ) -> dict[str, torch.Tensor]:
    """Samples ``idx`` of a pool as tensors holding exactly ``keys`` (see :mod:`vg3s.vfm.pretrain.objectives`).

    With ``frames = T > 1`` sample ``i`` is the window of key frames ``i - T + 1 .. i`` of one scene (the caller
    picks ``i`` with at least ``T - 1`` earlier frames in its scene): ``images [B, T, S, 3, H, W]``, the dense
    targets of the last frame. ``rng`` applies the photometric distortion of the occupancy training data per
    camera; ``None`` skips it.
    """
    unknown = sorted(set(keys) - set(BATCH_KEYS))
    if unknown:
        raise ValueError(f"make_batch: unknown batch keys {unknown}; known: {', '.join(BATCH_KEYS)}")
    window = idx[:, None] + np.arange(1 - frames, 1)  # [B, T]
    out: dict[str, torch.Tensor] = {}
    if "images" in keys:
        images = pool["images"][window].astype(np.float32) / 255.0  # [B, T, S, H, W, 3]
        if rng is not None:
            images = np.stack([[[photometric_distortion(im, rng) for im in views] for views in seq] for seq in images])
        images = np.ascontiguousarray(images.transpose(0, 1, 2, 5, 3, 4))
        out["images"] = torch.from_numpy(images if frames > 1 else images[:, 0])
    depth = pool["depth"][idx].astype(np.float32)
    k, c2r = pool["intrinsic"][idx], pool["cam_to_ref"][idx]
    if "depth" in keys:
        out["depth"] = torch.from_numpy(depth)
    if "valid" in keys:
        out["valid"] = torch.from_numpy(depth > 0)
    if "labels" in keys:
        out["labels"] = torch.from_numpy(pool["labels"][idx].astype(np.int64))
    if "points" in keys:
        out["points"] = torch.from_numpy(point_maps(depth, k, c2r).astype(np.float32))
    if "pose" in keys:
        out["pose"] = torch.from_numpy(pose_encoding(c2r, k, image_size))
    if "ego_points" in keys or "ego_pose" in keys:
        points, ego = temporal_targets(depth, k, pool["cam_to_ego"][idx], pool["ego_to_first"][window])
        if "ego_points" in keys:
            out["ego_points"] = torch.from_numpy(points.astype(np.float32))
        if "ego_pose" in keys:
            out["ego_pose"] = torch.from_numpy(ego)
    return out


def _batch_indices(step: int, batch: int, n: int, seed: int) -> np.ndarray:
    """Samples of step ``step``: consecutive slices of per-epoch permutations ``rng([seed, epoch])``."""
    flat = np.arange(step * batch, (step + 1) * batch)
    epochs, pos = flat // n, flat % n
    perms = {e: np.random.default_rng([seed, int(e)]).permutation(n) for e in set(epochs.tolist())}
    return np.array([perms[int(e)][p] for e, p in zip(epochs, pos)])


class _Checkpointer:
    """The run's ``checkpoint.pt``: the full training state of ``model`` / ``opt`` / ``scheduler`` (a
    :mod:`vg3s.training.checkpoint` file tagged :data:`CHECKPOINT_FORMAT`)."""

    def __init__(self, path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer,
                 scheduler: torch.optim.lr_scheduler.LRScheduler, cfg: PretrainConfig) -> None:
        self.path, self.model, self.opt, self.scheduler, self.cfg = path, model, opt, scheduler, cfg

    def save(self, step: int, history: list[dict]) -> None:
        state = {"model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                 "scheduler": self.scheduler.state_dict(), "step": step, "history": history,
                 "config": _jsonable(asdict(self.cfg))}
        save_checkpoint(self.path, state, fmt=CHECKPOINT_FORMAT)

    def load(self) -> tuple[int, list]:
        """Restore a run; a checkpoint of other settings (any but :data:`RESUMABLE_CHANGES`) is refused naming them."""
        if not self.path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {self.path}; run without --resume to start")
        try:
            state = load_checkpoint(self.path, fmt=CHECKPOINT_FORMAT)
        except CheckpointError as e:
            raise CheckpointError(f"--resume: {e}; delete {self.path} to start over") from e
        saved, now = state.get("config", {}), _jsonable(asdict(self.cfg))
        differ = [f"{k} (checkpoint {saved.get(k)!r}, now {v!r})" for k, v in now.items()
                  if k not in RESUMABLE_CHANGES and saved.get(k) != v]
        if differ:
            raise ValueError(f"--resume: checkpoint {self.path} was trained with other settings: {'; '.join(differ)}. "
                             f"Resume with the checkpoint's settings, or start a new run in another --out")
        self.model.load_state_dict(state["model"], strict=True)
        self.opt.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        return int(state["step"]), list(state["history"])


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


class _Model(torch.nn.Module):
    """Backbone + objective heads in one module so that one state dict / optimizer covers both."""

    def __init__(self, vfm: VFM, objective: torch.nn.Module) -> None:
        super().__init__()
        self.vfm, self.objective = vfm, objective

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.objective(self.vfm, batch)


def _update(model: _Model, ckpt: _Checkpointer, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
    """One optimisation step of ``model`` on ``batch`` (the objective's hooks around it); returns the losses."""
    cfg, objective, opt = ckpt.cfg, model.objective, ckpt.opt
    objective.begin_step(step, cfg.steps, cfg.seed)
    losses = model(batch)
    if not torch.isfinite(losses["loss"]):
        raise FloatingPointError(f"pretraining loss is {losses['loss'].item()} at step {step}; the last "
                                 f"good checkpoint is {ckpt.path} -- lower --lr or use --precision float32")
    opt.zero_grad(set_to_none=True)
    losses["loss"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    objective.before_update(step, cfg.steps)
    opt.step()
    ckpt.scheduler.step()
    objective.after_update(model.vfm, step, cfg.steps)
    return losses


def _finish(cfg: PretrainConfig, model: _Model, steps: int, history: list[dict], wall: float) -> PretrainResult:
    """Export the backbone and write ``run.json``."""
    out, objective = Path(cfg.out).expanduser(), model.objective
    backbone = export_backbone(model.vfm, cfg.family, out / f"{cfg.family}-{cfg.variant}-{cfg.objective}.safetensors",
                               metadata={"objective": cfg.objective, "steps": str(steps),
                                         "labels_used": str(objective.labels_used).lower()})
    run = {"config": _jsonable(asdict(cfg)), "pool_key": cfg.pool.key, "steps": steps, "wall_s": round(wall, 1),
           "labels_used": objective.labels_used, "history": history, "backbone": backbone.name}
    atomic_write_text(out / "run.json", json.dumps(run, indent=1))
    return PretrainResult(out, backbone, steps, history, wall, objective.labels_used)


def pretrain(cfg: PretrainConfig, resume: bool = False, show_progress: bool = True) -> PretrainResult:
    """Run (or continue, with ``resume``) the pretraining described by ``cfg``; export the backbone at the end."""

    out = Path(cfg.out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    spec = cfg.pool
    pool = load_pool(ensure_pool(spec, cfg.cache_dir, show_progress), spec)
    n = len(pool["images"])
    torch.manual_seed(cfg.seed)
    vfm = build_backbone(cfg.family, cfg.variant, cfg.precision)
    objective = make_objective(cfg.objective, cfg.family, vfm, spec.image_size, grad_weight=cfg.grad_weight,
                               frames=cfg.window)
    frames = objective.frames
    if frames > spec.frames_per_scene:
        raise ValueError(f"--window {frames} needs at least {frames} key frames per scene, the pool has --frames "
                         f"{spec.frames_per_scene}")
    # samples with enough earlier key frames in their scene to end a window of `frames`
    anchors = np.flatnonzero(np.arange(n) % spec.frames_per_scene >= frames - 1)
    model = _Model(vfm, objective)
    # the SSL teachers are part of the model (checkpointed, EMA-updated) but not of the optimizer
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg.lr,
                            weight_decay=cfg.weight_decay)
    scheduler = vggt_scheduler(opt, total_steps=cfg.steps, warmup=cfg.warmup)
    ckpt = _Checkpointer(out / "checkpoint.pt", model, opt, scheduler, cfg)
    step, history = ckpt.load() if resume else (0, [])
    model.train()
    t0 = time.perf_counter()
    wall_before = history[-1]["wall_s"] if history else 0.0
    bar = tqdm(total=cfg.steps, initial=step, desc=f"pretrain {cfg.family}-{cfg.variant} ({cfg.objective})",
               unit="step", disable=not show_progress)
    running: dict[str, float] = {}
    try:
        while step < cfg.steps:
            idx = anchors[_batch_indices(step, cfg.batch_size, len(anchors), cfg.seed)]
            rng = np.random.default_rng([cfg.seed, step, 1]) if cfg.photometric and not objective.augments else None
            batch = make_batch(pool, idx, spec.image_size, rng, objective.batch_keys, frames)
            lr = opt.param_groups[0]["lr"]  # this step's rate
            losses = _update(model, ckpt, batch, step)
            step += 1
            for k, v in losses.items():
                running[k] = running.get(k, 0.0) + float(v.detach())
            if step % cfg.log_every == 0 or step == cfg.steps:
                count = step % cfg.log_every or cfg.log_every
                rec = {"step": step, **{k: v / count for k, v in running.items()},
                       "lr": lr, "wall_s": wall_before + time.perf_counter() - t0}
                history.append(rec)
                running = {}
                bar.set_postfix(loss=f"{rec['loss']:.4f}")
            bar.update(1)
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                ckpt.save(step, history)
    except KeyboardInterrupt:
        ckpt.save(step, history)
        bar.close()
        raise
    bar.close()
    return _finish(cfg, model, step, history, wall_before + time.perf_counter() - t0)
