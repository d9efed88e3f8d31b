"""The statistics of a sweep report: per row n, mean and sample standard deviation; per row against the
reference row the difference of the means, its 95 % confidence interval and Welch's t-test.

Seeds are independent draws of a run, so two rows are compared as two independent samples with unequal
variances (Welch): ``d = mean_a - mean_b``, ``se = sqrt(s_a^2 / n_a + s_b^2 / n_b)``, the Welch-Satterthwaite
degrees of freedom ``df = se^4 / ((s_a^2 / n_a)^2 / (n_a - 1) + (s_b^2 / n_b)^2 / (n_b - 1))``, the interval
``d +- t_{0.975, df} * se`` and the two-sided p-value of ``scipy.stats.ttest_ind(a, b, equal_var=False)``. A row
with fewer than two values has no spread: no standard deviation, no interval and no test (a difference of
means only).

:func:`seeds_needed` answers the question an unresolved difference leaves: how many seeds per row would resolve
a difference of the observed size at the observed spread, with the usual 80 % power (two-sided t-test at ALPHA,
equal n per row, the pooled standard deviation ``sqrt((s_a^2 + s_b^2) / 2)``, the power from the noncentral t
distribution ``scipy.stats.nct``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Summary", "Comparison", "summarize", "compare", "seeds_needed", "ALPHA", "POWER"]

#: significance level: a difference with p < ALPHA is "resolved"; intervals are (1 - ALPHA) = 95 %
ALPHA = 0.05
#: the power :func:`seeds_needed` asks for
POWER = 0.8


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
    95 % interval ``(low, high)``, Welch's ``df``, ``t`` and two-sided ``p``; ``resolved`` when ``p < ALPHA``;
    ``needed``: the seeds per row that a true difference of this size at this spread needs for POWER
    (:func:`seeds_needed`; ``None`` beyond its limit)."""

    diff: float
    low: float | None = None
    high: float | None = None
    df: float | None = None
    t: float | None = None
    p: float | None = None
    needed: int | None = None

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
    return Comparison(diff, diff - half, diff + half, df, float(test.statistic), float(test.pvalue),
                      seeds_needed(diff, a.std, b.std))  # type: ignore[arg-type]


def seeds_needed(diff: float, std_a: float, std_b: float, power: float = POWER, limit: int = 1000) -> int | None:
    """Seeds per row (n >= 2) at which a two-sided t-test at ALPHA has ``power`` against a true difference
    ``diff`` with the pooled standard deviation of ``std_a`` and ``std_b``; ``None`` beyond ``limit`` (or for no
    difference). With no spread at all any n >= 2 resolves a non-zero difference."""
    from scipy import stats

    sd = math.sqrt((std_a**2 + std_b**2) / 2)
    if diff == 0.0:
        return None
    if sd == 0.0:
        return 2
    effect = abs(diff) / sd
    for n in range(2, limit + 1):
        df = 2 * n - 2
        crit = float(stats.t.ppf(1 - ALPHA / 2, df))
        nc = effect * math.sqrt(n / 2)
        if float(stats.nct.sf(crit, df, nc) + stats.nct.cdf(-crit, df, nc)) >= power:
            return n
    return None
