"""Warm-up + cosine schedules: the occupancy training's (timm CosineLRScheduler(warmup_prefix=True) values, peak
reached after warm-up) and the pretraining's (VGGT's, the rates it always had, bit for bit)."""

from __future__ import annotations

import math

import pytest
import torch

from vg3s.training.schedule import build_scheduler, vggt_lr_factor, vggt_scheduler, warmup_cosine_lr


def _timm_reference(t: int, lr: float, total: int, warmup: int, start: float, ratio: float) -> float:
    # independent formulation of timm's CosineLRScheduler (cycle_limit=1, warmup_prefix=True)
    if t < warmup:
        return start + t * (lr - start) / warmup
    lr_min = ratio * lr
    return lr_min + 0.5 * (lr - lr_min) * (1 + math.cos(math.pi * (t - warmup) / (total - warmup)))


def test_schedule_matches_reference_formula_and_endpoints():
    kw = dict(base_lr=2e-4, total_steps=2000, warmup_steps=500, warmup_start_lr=1e-6, min_lr_ratio=0.1)
    assert warmup_cosine_lr(0, **kw) == pytest.approx(1e-6)
    assert warmup_cosine_lr(250, **kw) == pytest.approx(1e-6 + 0.5 * (2e-4 - 1e-6))
    assert warmup_cosine_lr(500, **kw) == pytest.approx(2e-4)  # the peak
    assert warmup_cosine_lr(2000, **kw) == pytest.approx(2e-5)
    for t in (0, 1, 499, 500, 501, 1234, 1999):
        assert warmup_cosine_lr(t, **kw) == pytest.approx(_timm_reference(t, 2e-4, 2000, 500, 1e-6, 0.1))
    # rises during warm-up, never rises afterwards
    lrs = [warmup_cosine_lr(t, **kw) for t in range(2001)]
    assert all(a < b for a, b in zip(lrs[:500], lrs[1:501]))
    assert all(a >= b for a, b in zip(lrs[500:], lrs[501:]))


def test_scheduler_drives_param_groups_and_resumes():
    def make():
        p = torch.nn.Parameter(torch.zeros(1))
        opt = torch.optim.AdamW([{"params": [p]}, {"params": [torch.nn.Parameter(torch.zeros(1))], "lr": 1e-4}],
                                lr=1e-3)
        return opt, build_scheduler(opt, total_steps=100, warmup_steps=10, warmup_start_lr=1e-6, min_lr_ratio=0.1)

    opt, sched = make()
    seen = []
    for _ in range(40):
        opt.step()
        sched.step()
        seen.append([g["lr"] for g in opt.param_groups])
    assert seen[-1][0] == pytest.approx(warmup_cosine_lr(40, base_lr=1e-3, total_steps=100, warmup_steps=10,
                                                         warmup_start_lr=1e-6, min_lr_ratio=0.1))
    assert seen[-1][1] == pytest.approx(seen[-1][0] / 10)  # each group keeps its own base lr
    opt2, sched2 = make()
    sched2.load_state_dict(sched.state_dict())
    opt2.step()
    sched2.step()
    opt.step()
    sched.step()
    assert [g["lr"] for g in opt2.param_groups] == pytest.approx([g["lr"] for g in opt.param_groups])


def test_bad_schedule_settings_are_named():
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
    with pytest.raises(ValueError, match="min_lr_ratio"):
        build_scheduler(opt, total_steps=10, warmup_steps=1, warmup_start_lr=0.0, min_lr_ratio=2.0)
    with pytest.raises(ValueError, match="total_steps"):
        build_scheduler(opt, total_steps=0, warmup_steps=1, warmup_start_lr=0.0, min_lr_ratio=0.1)


def test_the_old_import_path_still_works():
    from vg3s.engine import lr_schedule

    assert lr_schedule.build_scheduler is build_scheduler and lr_schedule.warmup_cosine_lr is warmup_cosine_lr


def _vggt_reference(step: int, total: int, warmup: float) -> float:
    # the pretraining loop's own schedule before it moved here, verbatim
    w = max(1, round(warmup * total))
    if step < w:
        return (step + 1) / w
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - w) / max(1, total - w))))


@pytest.mark.parametrize(("total", "warmup"), [(1, 0.05), (12, 0.05), (60, 0.05), (1000, 0.05), (50, 0.2), (7, 0.0)])
def test_the_pretraining_schedule_sets_the_rates_it_always_set(total, warmup):
    """Every step's rate is exactly ``lr * factor(step)``, as the loop set it by hand before, including a resumed
    scheduler's."""
    lr = 3e-3
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=lr)
    sched = vggt_scheduler(opt, total_steps=total, warmup=warmup)
    seen = []
    for step in range(total):
        assert vggt_lr_factor(step, total, warmup) == _vggt_reference(step, total, warmup)
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
        if step == total // 2:  # a resumed run: a fresh optimizer + scheduler loaded from the state dicts
            state = opt.state_dict(), sched.state_dict()
            opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=lr)
            sched = vggt_scheduler(opt, total_steps=total, warmup=warmup)
            opt.load_state_dict(state[0])
            sched.load_state_dict(state[1])
    assert seen == [lr * _vggt_reference(step, total, warmup) for step in range(total)]
