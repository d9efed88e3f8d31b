"""The contracts' value checks: :func:`check` for the cheap ones, and the sanity checks that cost a host
synchronisation, run only when they are due.

``if not torch.isfinite(x).all(): raise ...`` turns a device tensor into a Python bool: on CUDA the host
waits for every queued kernel at each such check, which stalls the training step's pipeline (the VFM's
images, the pyramid, ``lidar2img`` and the Gaussians are checked at every step, plus the lifter's
``lidar2img`` inversion, the Gaussian scales and the FPS inputs). Those checks go through this module:

* outside a training step (library calls, evaluation, tests) they always run;
* inside one the trainer decides with :func:`due`: every ``kernels.check_finite_every`` training steps
  (default 100, the first step included; ``0`` = never), and at every step when the environment variable
  ``VG3S_DEBUG`` is set to anything but ``""`` / ``0``;
* the trainer's own NaN policy (``train.nan_policy``: the loss and the gradient norm of every step, decided
  on the device and read back every ``train.sync_every`` steps) is separate, so a NaN that appears between
  two checked steps still stops or skips the step -- the checks here only make the error name its origin
  (which input, which tensor) when they run.

The state is process-wide, like :mod:`vg3s.ops.dispatch`'s setting. It lives with the contracts because
:meth:`vg3s.interfaces.GaussianSet.check_finite` uses it; :mod:`vg3s.ops.checks` re-exports it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch
from torch import Tensor

from vg3s.errors import ContractError

__all__ = ["check", "enabled", "finite_checks", "due", "debug", "check_finite"]


def check(cond: bool, msg: str) -> None:
    """Raise a :class:`~vg3s.errors.ContractError` with ``msg`` unless ``cond`` (shape / type checks: no sync)."""
    if not cond:
        raise ContractError(msg)


class _State:
    on = True


_S = _State()


def debug() -> bool:
    """Whether ``VG3S_DEBUG`` asks for every check at every step (read at each call, so tests can set it)."""
    return os.environ.get("VG3S_DEBUG", "") not in ("", "0")


def enabled() -> bool:
    """Whether the checks run now."""
    return _S.on or debug()


@contextlib.contextmanager
def finite_checks(on: bool) -> Iterator[None]:
    """Run the block with the checks on or off (``VG3S_DEBUG`` keeps them on), restored after it."""
    before = _S.on
    _S.on = bool(on)
    try:
        yield
    finally:
        _S.on = before


def due(step: int, every: int) -> bool:
    """Whether training step ``step`` (0-based) runs the checks: every ``every``-th step (0 = never), or all
    steps under ``VG3S_DEBUG``."""
    if every < 0:
        raise ValueError(f"kernels.check_finite_every must be >= 0 (0 = never), got {every}")
    return debug() or (every > 0 and step % every == 0)


def check_finite(t: Tensor, what: str, hint: str) -> None:
    """Raise a :class:`~vg3s.errors.ContractError` ``"<what> has <n> NaN/inf value(s); <hint>"`` when the
    checks are on and ``t`` holds a non-finite value."""
    if enabled():
        bad = ~torch.isfinite(t)
        if bool(bad.any()):

            raise ContractError(f"{what} has {int(bad.sum())} NaN/inf value(s); {hint}")

