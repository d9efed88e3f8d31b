"""The learning-rate schedule's former home: it lives in :mod:`vg3s.training.schedule` (shared with pretraining)."""

from vg3s.training.schedule import build_scheduler, warmup_cosine_lr

__all__ = ["warmup_cosine_lr", "build_scheduler"]
