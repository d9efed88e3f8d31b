"""Scale-specific resampling by a factor ``tau`` (LSFP eq. 11 and DPT's resize layers).

The paper only says "scale-adaptive convolutional resampling"; we follow the resize layers of
VGGT's DPT head, whose factors x4 / x2 / x1 / x0.5 are exactly the paper's ``tau``:

* ``tau = n >= 2`` (whole): ``ConvTranspose2d(k=n, s=n)`` -- each input pixel becomes an ``n x n``
  patch, output ``n h x n w`` (DPT: k4 s4 and k2 s2);
* ``tau = 1``: identity (DPT too);
* ``tau = 1/n``: ``Conv2d(k=2n-1, s=n, p=n-1)`` -- DPT's k3 s2 p1 for ``n = 2`` -- output
  ``ceil(h / n) x ceil(w / n)``: an odd grid such as VGGT's 21 x 37 for nuScenes becomes 11 x 19,
  so ``tau * grid`` need not be whole when downsampling.

Any other ``tau`` (1.5, 0.4, ...) has no such layer and is rejected by :func:`tau_error`.
The level's stride in input pixels is ``token_stride / tau`` in every case.
"""

from __future__ import annotations

import math
from fractions import Fraction

from torch import nn

__all__ = ["tau_error", "scaled_size", "make_resample"]


def _as_fraction(tau: float) -> Fraction:
    return Fraction(tau).limit_denominator(1 << 16)


def tau_error(tau: float, grid: tuple[int, int]) -> str | None:
    """``None`` if ``tau`` is a whole number or ``1/n``; otherwise why not, with the grid it would give."""
    if isinstance(tau, bool) or not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau > 0):
        return f"scale factor {tau!r} must be a positive number: a whole number n or 1/n"
    f = _as_fraction(tau)
    if abs(float(f) - tau) <= 1e-9 and (f.numerator == 1 or f.denominator == 1):
        return None
    h, w = grid
    near = float(round(tau)) if tau >= 1 else 1.0 / round(1.0 / tau)
    return (f"scale factor {tau} is neither a whole number n (x n, transposed conv) nor 1/n (/ n, strided "
            f"conv), so no resize layer maps the {h}x{w} patch grid to {tau * h:g}x{tau * w:g}; use e.g. {near:g}")


def scaled_size(grid: tuple[int, int], tau: float) -> tuple[int, int]:
    """Output grid of :func:`make_resample` for an input ``grid = (h, w)``."""
    f = _as_fraction(tau)
    h, w = grid
    if f.denominator == 1:
        return h * f.numerator, w * f.numerator
    n = f.denominator
    return -(-h // n), -(-w // n)


def make_resample(channels: int, tau: float) -> nn.Module:
    """The resampling layer for ``tau`` on ``[B, channels, h, w]`` maps (see the module docstring)."""
    f = _as_fraction(tau)
    if f == 1:
        return nn.Identity()
    if f.denominator == 1:
        n = f.numerator
        return nn.ConvTranspose2d(channels, channels, kernel_size=n, stride=n)
    n = f.denominator
    return nn.Conv2d(channels, channels, kernel_size=2 * n - 1, stride=n, padding=n - 1)
