"""The app config's schema: one dataclass per node (torch-free; registered in Hydra's ConfigStore).

``conf/config.yaml`` starts from :class:`AppConfig` (ConfigStore name ``vg3s_app``), so Hydra / OmegaConf check
every key and type of the composed config: ``train.epoks=3`` or ``train.lr=abc`` fail with the full dotted key,
and :func:`vg3s.registry.schema.check_command_line` reports all such problems of a command line at once. Value
rules (``train.lr > 0``) are each class's :meth:`problems`. Defaults are the paper's settings; each class's
``presets["demo"]`` holds what the demo preset (``preset=demo``, the default run) substitutes, the one place it
is defined (:mod:`vg3s.registry.hydra`). The plugin nodes (``vfm``, ``adapter``), the occupancy head
(``decoder``) and the dataset (``data``) are typed by their own config classes, chosen by their groups.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, ClassVar

from omegaconf import II

from vg3s.ops import BACKENDS
from vg3s.registry.schema import RUN_NAME_PATTERN, Node

__all__ = ["TASKS", "PRECISIONS", "NAN_POLICIES", "AppConfig", "TrainConfig", "EvalConfig",
           "PredictConfig", "CacheConfig", "ModelConfig", "SplatConfig", "LossConfig", "KernelsConfig",
           "PresetConfig", "ReportConfig"]

TASKS = ("train", "eval", "predict")
#: ``train.precision`` (autocast of the forward); the VFM's own ``compute_dtype`` adds ``auto``
PRECISIONS = ("float32", "bfloat16")
NAN_POLICIES = ("stop", "skip")


def _positive_or_none(value: Any) -> bool:
    return value is None or value > 0


@dataclass
class TrainConfig(Node):
    """``train``: the optimisation (reference GaussianFormer-2 ``_base_/misc.py`` + the paper).

    Attributes:
        epochs: passes over the training split (reference schedule: 20; the paper does not state it).
        max_steps: total optimizer steps; overrides ``epochs`` when set.
        stop_after: stop (checkpoint + status ``interrupted``) after this step, as SIGINT/SIGTERM would.
        batch_size: samples per step and process (reference: 1 per GPU).
        lr: peak learning rate (paper 2e-4), AdamW.
        vfm_lr_mult: lr factor of a trainable VFM (reference: ResNet backbone x 0.1); frozen VFMs never train.
        weight_decay: AdamW weight decay (0.01).
        warmup_iters: linear warm-up steps from ``warmup_start_lr`` (paper 500), then a cosine per step.
        warmup_start_lr: lr at step 0 (1e-6).
        min_lr_ratio: the cosine ends at ``min_lr_ratio * lr`` (reference timm ``lr_min``).
        grad_clip: max gradient norm (reference 35); ``None`` disables clipping.
        precision: ``float32`` or ``bfloat16`` (autocast of the VFM-adapter-decoder forward; splatting and the
            loss stay float32).
        compile: ``torch.compile`` the adapter and the decoder (in place: the checkpoint keys do not change; the
            custom ops trace through their fake implementations).
        nan_policy: ``stop`` (checkpoint the last good weights and fail) or ``skip`` (drop the update, count it).
        log_every: steps between curve points / log lines.
        sync_every: the step's values (loss terms, gradient norm, the NaN verdict) come back to the host every
            this many steps, one synchronisation for all of them: between, a GPU runs the queued steps without
            the host waiting. A bad step's update is still never applied (decided on the device); with
            ``nan_policy=stop`` no later one is either, and the run stops at the read-back. ``1`` reads every step.
        eval_every / ckpt_every: steps between evaluations / checkpoints; ``None`` = every epoch.
        ckpt_every_minutes: also checkpoint when this much time passed since the last one; ``None`` = off.
        keep_last: step checkpoints kept (``checkpoints/step_N.pt``; ``last.pt`` links the newest); ``None`` = all.
        tensorboard: also write TensorBoard events when the ``tensorboard`` package is installed.
        vfm_in_workers: the frozen VFM runs in the data-loader workers, a batch ahead of the step, which then
            starts with its tokens (:mod:`vg3s.engine.data`); training and evaluation alike. ``null``: on for a
            single process on the CPU with a frozen VFM and at least two torch threads; ``true`` also under DDP
            (an error on a GPU or with a trained VFM); ``false``: the VFM runs in the step.
    """

    epochs: int = 20
    max_steps: int | None = None
    stop_after: int | None = None
    batch_size: int = 1
    lr: float = 2.0e-4
    vfm_lr_mult: float = 0.1
    weight_decay: float = 0.01
    warmup_iters: int = 500
    warmup_start_lr: float = 1.0e-6
    min_lr_ratio: float = 0.1
    grad_clip: float | None = 35.0
    precision: str = "float32"
    compile: bool = False
    nan_policy: str = "stop"
    log_every: int = 50
    sync_every: int = 10
    eval_every: int | None = None
    ckpt_every: int | None = None
    ckpt_every_minutes: float | None = None
    keep_last: int | None = 1
    tensorboard: bool = True
    vfm_in_workers: bool | None = None
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        # 96 training samples (24 scenes) x 5 epochs = 480 steps (about 10 minutes on an idle 2-core AVX2 CPU);
        # a short run: a higher peak than the paper's 2e-4 with the same warm-up + cosine shape; evaluation and
        # checkpoints at steps 160, 320 and 480
        "demo": {"epochs": 5, "lr": 2.0e-3, "warmup_iters": 30, "eval_every": 160, "ckpt_every": 160,
                 "log_every": 10},
        # the tables' demo schedule (preset.schedule=table, set by +experiment=table*): 96 samples x 3 epochs =
        # 288 steps, one evaluation (the final one) and one checkpoint, so a 3-seed table fits 2 cores in
        # <= 75 min (benchmarks/RESULTS.md, "Paper tables at demo scale"); the rest as the demo
        "demo/table": {"epochs": 3, "eval_every": 288, "ckpt_every": 288},
    }

    def problems(self) -> list[str]:
        p = []
        for name in ("epochs", "batch_size", "log_every", "sync_every"):
            if getattr(self, name) < 1:
                p.append(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("max_steps", "stop_after", "eval_every", "ckpt_every", "keep_last"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                p.append(f"{name}: must be >= 1 or null, got {getattr(self, name)}")
        for name in ("lr", "warmup_start_lr"):
            if getattr(self, name) <= 0:
                p.append(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.vfm_lr_mult < 0 or self.weight_decay < 0 or self.warmup_iters < 0:
            p.append(f"vfm_lr_mult, weight_decay and warmup_iters must be >= 0, got {self.vfm_lr_mult}, "
                     f"{self.weight_decay}, {self.warmup_iters}")
        if not 0 <= self.min_lr_ratio <= 1:
            p.append(f"min_lr_ratio: must be in [0, 1], got {self.min_lr_ratio}")
        if not _positive_or_none(self.grad_clip):
            p.append(f"grad_clip: must be > 0 or null (no clipping), got {self.grad_clip}")
        if not _positive_or_none(self.ckpt_every_minutes):
            p.append(f"ckpt_every_minutes: must be > 0 or null (off), got {self.ckpt_every_minutes}")
        if self.precision not in PRECISIONS:
            p.append(f"precision: must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.nan_policy not in NAN_POLICIES:
            p.append(f"nan_policy: must be one of {', '.join(NAN_POLICIES)}, got {self.nan_policy!r}")
        return p


@dataclass
class EvalConfig(Node):
    """``eval``: validation (after training, every ``train.eval_every`` steps, and ``task=eval``).

    Attributes:
        batch_size: samples per forward.
        baselines: also score the all-empty and the per-voxel most-frequent-label predictors.
    """

    batch_size: int = 1
    baselines: bool = True

    def problems(self) -> list[str]:
        return [] if self.batch_size >= 1 else [f"batch_size: must be >= 1, got {self.batch_size}"]


@dataclass
class PredictConfig(Node):
    """``predict``: ``task=predict`` writes SurroundOcc-format predictions (and pictures) of validation samples.

    Attributes:
        num_samples: the first N validation samples; ``None`` = all.
        pictures: also draw the bird's-eye / 3D / per-class pictures.
        ply: also export the last block's Gaussians (3D Gaussian Splatting PLY) and the predicted and
            ground-truth voxels (PLY meshes); needs ``plyfile`` (``pip install 'vg3s[viz]'``).
        viewer: also write the interactive HTML viewer of each sample (``vg3s.viz``).
        min_opacity: the Gaussian PLY keeps the Gaussians with at least this opacity (0 = all).
    """

    num_samples: int | None = 4
    pictures: bool = True
    ply: bool = True
    viewer: bool = True
    min_opacity: float = 0.0

    def problems(self) -> list[str]:
        p = []
        if not (self.num_samples is None or self.num_samples >= 1):
            p.append(f"num_samples: must be >= 1 or null (all), got {self.num_samples}")
        if not 0.0 <= self.min_opacity <= 1.0:
            p.append(f"min_opacity: must be in [0, 1], got {self.min_opacity}")
        return p


@dataclass
class CacheConfig(Node):
    """``vfm_cache``: opt-in on-disk cache of frozen-VFM tokens shared by the jobs of a sweep
    (:mod:`vg3s.vfm.token_cache`; keyed by the VFM's weights and the exact input images). A trainable VFM (the
    ResNet baseline) is not cached, with a warning: its tokens change at every step.

    Attributes:
        enabled: use the cache.
        dir: where entries are kept.
        max_gb: least recently used entries are evicted beyond this size.
    """

    enabled: bool = False
    dir: str = "~/.cache/vg3s/tokens"
    max_gb: float = 4.0

    def problems(self) -> list[str]:
        return [] if self.max_gb > 0 else [f"max_gb: must be > 0, got {self.max_gb}"]


@dataclass
class SplatConfig(Node):
    """``model.splat``: Gaussian-to-voxel splatting (reference GaussianFormer-2).

    Attributes:
        scale_multiplier: ``k``: each Gaussian touches a cube of ``ceil(k max(s) / voxel)`` voxels (reference 4).
    """

    scale_multiplier: float = 4.0

    def problems(self) -> list[str]:
        return [] if self.scale_multiplier > 0 else [f"scale_multiplier: must be > 0, got {self.scale_multiplier}"]


@dataclass
class LossConfig(Node):
    """``model.loss``: reference GaussianFormer-2 ``OccupancyLoss`` weights (the paper's lambda and beta); the depth
    loss weight is ``decoder.depth_loss_weight``.

    Attributes:
        ce_weight: lambda of the class-weighted cross entropy (10).
        lovasz_weight: beta of the Lovasz-softmax loss (1).
    """

    ce_weight: float = 10.0
    lovasz_weight: float = 1.0

    def problems(self) -> list[str]:
        ok = self.ce_weight >= 0 and self.lovasz_weight >= 0
        return [] if ok else [f"ce_weight and lovasz_weight must be >= 0, got {self.ce_weight}, {self.lovasz_weight}"]


@dataclass
class ModelConfig(Node):
    """``model``: how the pieces are joined.

    Attributes:
        dim: ``D``, the adapter's output width; the decoder's width (``decoder.dim``, paper 128) by default.
        splat: :class:`SplatConfig`.
        loss: :class:`LossConfig`.
    """

    dim: int = II("decoder.dim")
    splat: SplatConfig = field(default_factory=SplatConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def problems(self) -> list[str]:
        return [] if self.dim >= 1 else [f"dim: must be >= 1, got {self.dim}"]


@dataclass
class KernelsConfig(Node):
    """``kernels``: where the custom ops (splatting, deformable sampling, sparse conv, FPS, dropout) run.

    Attributes:
        backend: ``auto`` (C++ on CPU / Triton on CUDA when available, else PyTorch), ``native`` (insist) or
            ``torch`` (the pure-PyTorch reference paths); :mod:`vg3s.ops.dispatch`.
        check_finite_every: training steps between the NaN/inf checks of the inputs, pyramids and Gaussians (each
            a host synchronisation on GPU; :mod:`vg3s.ops.checks`); ``0`` = never; ``VG3S_DEBUG=1`` checks every
            step. ``train.nan_policy`` still judges the loss of every step (on the device, read back every
            ``train.sync_every`` steps).
    """

    backend: str = "auto"
    check_finite_every: int = 100

    def problems(self) -> list[str]:
        p = []
        if self.backend not in BACKENDS:
            p.append(f"backend: must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.check_finite_every < 0:
            p.append(f"check_finite_every: must be >= 0 (0 = never), got {self.check_finite_every}")
        return p


@dataclass
class PresetConfig(Node):
    """``preset``: which preset the components' ``presets`` dicts take their values from (set by ``preset=NAME``).

    Attributes:
        name: ``paper`` (every component's own defaults) or ``demo`` (CPU-sized; the default run).
        schedule: a named schedule within the preset: a component's ``presets["<name>/<schedule>"]`` values come
            before its ``presets[name]``. The ``+experiment=`` tables set ``table``: at the demo preset the shorter
            schedule that fits a whole 3-seed table on 2 cores (:class:`TrainConfig`); the paper preset has no
            ``paper/table`` values, so its tables train the paper's schedule.
    """

    name: str = "paper"
    schedule: str | None = None


@dataclass
class ReportConfig(Node):
    """``report``: how ``python -m vg3s report`` lays out the sweep a job belongs to (docs/engine.md, "Sweep reports").

    The ``+experiment=`` presets set ``table`` and ``row``; an ad-hoc sweep leaves them unset and its rows are the
    overrides that differ between its jobs (``adapter=meanpool``), seeds aggregated.

    Attributes:
        table: a table of :mod:`vg3s.report.paper`, or ``None`` (an ad-hoc sweep).
        row: the job's row key (usually a Hydra choice, e.g. ``${hydra:runtime.choices.adapter}``); ``None``: the
            overrides that set this job apart from the others of its sweep.
        reference: the row every other row is compared with (difference, 95 % CI, Welch's t-test): a row key
            (``hgfa``, ``K=4``, ``adapter=hgfa``) or, in an ad-hoc sweep, the swept value alone (``hgfa``);
            ``None``: the paper table's reference row (Table 2: the ResNet baseline, 3 and 4: HGFA, 5: K = 4), in
            an ad-hoc sweep the first row.
        row_suffix: appended to a table's row key by a control pipeline (``vggt_random_hgfa`` sets ``_random``),
            so that a control stands beside its family's row instead of merging with it (Table 2's ``vggt`` and
            ``vggt_random``).
    """

    table: str | None = None
    row: str | None = None
    reference: str | None = None
    row_suffix: str = ""


_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?|mps|xpu(:\d+)?")
_RUN_NAME = re.compile(RUN_NAME_PATTERN)


@dataclass
class AppConfig(Node):
    """The root of the composed config (``python -m vg3s --cfg job`` prints it).

    Attributes:
        task: ``train``, ``eval`` or ``predict``.
        seed: seeds Python, numpy and torch (rank ``r`` trains with ``seed + r``).
        device: ``auto`` (CUDA when available, else CPU), ``cpu``, ``cuda`` or ``cuda:N``.
        ckpt: a checkpoint file or training run dir to evaluate / predict with (``task=eval|predict``).
        resume: continue training: ``auto`` (the newest usable checkpoint of this run dir and of the runs it
            continues, else from scratch), a run dir (the same search from there) or a checkpoint file.
        run_name: a stable run dir ``outputs/runs/NAME`` (e.g. ``run_name=${oc.env:SLURM_JOB_ID}``): with
            ``resume=auto`` a requeued or restarted job continues in place; ``None``: ``outputs/DATE/TIME``.
        run_dir: an explicit run directory (wins over Hydra's ``hydra.run.dir`` and ``run_name``).
        retain_freed_memory: CPU runs: glibc keeps freed memory for reuse instead of re-faulting it, for the
            duration of the run (:mod:`vg3s.engine.memory`).
        report: how the sweep report lays this job out (:class:`ReportConfig`; the presets set it).
        vfm / adapter / decoder / data: the chosen plugins' / components' nodes (``+vfm=``, ``+adapter=``,
            ``decoder=``, ``data=``), typed by their own config classes.
    """

    task: str = "train"
    seed: int = 0
    device: str = "auto"
    ckpt: str | None = None
    resume: str | None = None
    run_name: str | None = None
    run_dir: str | None = None
    retain_freed_memory: bool = True
    preset: PresetConfig = field(default_factory=PresetConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    kernels: KernelsConfig = field(default_factory=KernelsConfig)
    vfm_cache: CacheConfig = field(default_factory=CacheConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    predict: PredictConfig = field(default_factory=PredictConfig)
    report: ReportConfig = field(default_factory=ReportConfig)
    vfm: Any = None
    adapter: Any = None
    decoder: Any = None
    data: Any = None

    def problems(self) -> list[str]:
        p = []
        if self.task not in TASKS:
            p.append(f"task: must be one of {', '.join(TASKS)}, got {self.task!r}")
        if not _DEVICE.fullmatch(str(self.device)):
            p.append(f"device: must be auto, cpu, cuda or cuda:N, got {self.device!r}")
        if self.run_name is not None and not _RUN_NAME.fullmatch(str(self.run_name)):
            p.append(f"run_name: must be a plain name (letters, digits, '.', '_', '-'), got {self.run_name!r}; "
                     "use run_dir=PATH for a directory elsewhere")
        return p
