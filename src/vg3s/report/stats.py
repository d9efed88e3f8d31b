"""The statistics of a sweep report: per row n, mean and sample standard deviation; per row against the
reference row the difference of the means, its 95 % confidence interval and Welch's t-test.

Seeds are independent draws of a run, so two rows are compared as two independent samples with unequal
variances (Welch): ``d = mean_a - mean_b``, ``se = sqrt(s_a^2 / n_a + s_b^2 / n_b)``, the Welch-Satterthwaite
degrees of freedom ``df = se^4 / ((s_a^2 / n_a)^2 / (n_a - 1) + (s_b^2 / n_b)^2 / (n_b - 1))``, the interval
``d +- t_{0.975, df} * se`` and the two-sided p-value of ``scipy.stats.ttest_ind(a, b, equal_var=False)``. A row
with fewer than two values has no spread: no standard deviation, no interval and no test (a difference of
means only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Summary", "Comparison", "summarize", "compare", "ALPHA"]

#: significance level: a difference with p < ALPHA is "resolved"; intervals are (1 - ALPHA) = 95 %
ALPHA = 0.05


@dataclass(frozen=True)
class Summary:
    """``n`` values: their mean and sample standard deviation (``ddof = 1``; ``None`` below two values)."""

    n: int
    mean: float | None
    std: float | None

    @property
    def spread(self) -> bool:
        return self.std is not None


@dataclass(frozen=True)
class Comparison:
    """A row against the reference row: ``diff`` = row mean - reference mean; with a spread on both sides the
    95 % interval ``(low, high)``, Welch's ``df``, ``t`` and two-sided ``p``; ``resolved`` when ``p < ALPHA``."""

    diff: float
    low: float | None = None
    high: float | None = None
    df: float | None = None
    t: float | None = None
    p: float | None = None

    @property
    def spread(self) -> bool:
        return self.p is not None

    @property
    def resolved(self) -> bool:
        return self.p is not None and self.p < ALPHA


def summarize(values: list[float]) -> Summary:
    n = len(values)
    if n == 0:
        return Summary(0, None, None)
    mean = math.fsum(values) / n
    if n == 1:
        return Summary(1, mean, None)
    return Summary(n, mean, math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1)))


def compare(values: list[float], reference: list[float]) -> Comparison | None:
    """``values`` against ``reference`` (``None`` when either is empty); interval and test need two values on
    each side and a non-zero standard error."""
    from scipy import stats

    a, b = summarize(values), summarize(reference)
    if not a.n or not b.n:
        return None
    diff = a.mean - b.mean  # type: ignore[operator]
    if not (a.spread and b.spread):
        return Comparison(diff)
    va, vb = a.std**2 / a.n, b.std**2 / b.n  # type: ignore[operator]
    se = math.sqrt(va + vb)
    if se == 0.0:  # every value equal on both sides: no spread to test against
        return Comparison(diff)
    df = (va + vb) ** 2 / (va**2 / (a.n - 1) + vb**2 / (b.n - 1))
    half = float(stats.t.ppf(1 - ALPHA / 2, df)) * se
    test = stats.ttest_ind(values, reference, equal_var=False)
    return Comparison(diff, diff - half, diff + half, df, float(test.statistic), float(test.pvalue))
