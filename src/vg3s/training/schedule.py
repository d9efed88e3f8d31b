"""Per-iteration learning-rate schedules: a linear warm-up, then a half cosine, stepped by one ``LambdaLR``.

Occupancy training (the paper): "a cosine annealing learning rate schedule, preceded by a 500-iteration linear
warm-up to a peak learning rate of 2e-4". Where it is silent we follow the reference GaussianFormer-2 setup
(timm ``CosineLRScheduler`` stepped every iteration, ``lr_min = 0.1 * lr``, warm-up from 1e-6): the rate rises
linearly from ``warmup_start_lr`` to ``lr`` over ``warmup_steps`` iterations, then follows a half cosine from
``lr`` down to ``min_lr_ratio * lr`` over the remaining iterations. The cosine starts at the end of the warm-up
(timm's ``warmup_prefix=True``), so the peak is reached as the paper states; the reference's
``warmup_prefix=False`` differs by 500 of ~560k iterations at paper scale but would skip the peak in a short
demo run (:func:`warmup_cosine_lr`, :func:`build_scheduler`).

VFM pretraining (VGGT's ``training/config``): the warm-up counts the iteration being taken, from ``lr / w`` to
``lr`` over the first ``w`` iterations, and the cosine ends at 0 (:func:`vggt_lr_factor`,
:func:`vggt_scheduler`).

Both are :class:`LambdaLR` schedulers: ``scheduler.step()`` once per optimizer step, and the state dict holds
only the iteration count, so a resumed run reproduces the same rates.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

__all__ = ["warmup_cosine_lr", "build_scheduler", "vggt_lr_factor", "vggt_scheduler"]


def warmup_cosine_lr(step: int, *, base_lr: float, total_steps: int, warmup_steps: int, warmup_start_lr: float,
                     min_lr_ratio: float) -> float:
    """The learning rate of iteration ``step`` (0-based; ``step`` updates have been made before it)."""
    if step < warmup_steps:
        return warmup_start_lr + (base_lr - warmup_start_lr) * step / warmup_steps
    lr_min = min_lr_ratio * base_lr
    t = min(step - warmup_steps, total_steps - warmup_steps) / max(total_steps - warmup_steps, 1)
    return lr_min + 0.5 * (base_lr - lr_min) * (1.0 + math.cos(math.pi * t))


def build_scheduler(optimizer: Optimizer, *, total_steps: int, warmup_steps: int, warmup_start_lr: float,
                    min_lr_ratio: float) -> LambdaLR:
    """A :class:`LambdaLR` applying :func:`warmup_cosine_lr` to every parameter group's initial lr."""
    if total_steps < 1:
        raise ValueError(f"the schedule needs total_steps >= 1, got {total_steps}")
    if warmup_steps < 0 or not 0.0 <= min_lr_ratio <= 1.0:
        raise ValueError(f"train.warmup_iters must be >= 0 and train.min_lr_ratio in [0, 1], got {warmup_steps} "
                         f"and {min_lr_ratio}")
    bases = [g["lr"] for g in optimizer.param_groups]

    def factor(base: float) -> Callable[[int], float]:
        def f(step: int) -> float:
            return warmup_cosine_lr(step, base_lr=base, total_steps=total_steps, warmup_steps=warmup_steps,
                                    warmup_start_lr=min(warmup_start_lr, base), min_lr_ratio=min_lr_ratio) / base
        return f

    return LambdaLR(optimizer, [factor(b) for b in bases])


def vggt_lr_factor(step: int, total: int, warmup: float) -> float:
    """Iteration ``step``'s fraction of the peak: linear warm-up from ~0 over ``warmup * total`` steps (at least
    one), then a cosine to 0."""
    w = max(1, round(warmup * total))
    if step < w:
        return (step + 1) / w
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - w) / max(1, total - w))))


def vggt_scheduler(optimizer: Optimizer, *, total_steps: int, warmup: float) -> LambdaLR:
    """A :class:`LambdaLR` applying :func:`vggt_lr_factor` (``warmup``: a fraction of ``total_steps``)."""

    def f(step: int) -> float:
        return vggt_lr_factor(step, total_steps, warmup)

    return LambdaLR(optimizer, f)
