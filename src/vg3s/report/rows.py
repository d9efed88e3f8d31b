"""A sweep's jobs as table rows: their seeds' metrics per row, and each row's comparison with the reference row
(the difference, its 95 % confidence interval and Welch's p-value, :mod:`vg3s.report.stats`)."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from vg3s.data.labels import LabelSpec

from .collect import JobResult
from .paper import PaperTable
from .stats import Comparison

__all__ = ["TableRow", "build_rows", "compare_rows", "ADHOC"]

#: the name of the table of a sweep no ``+experiment=`` preset laid out
ADHOC = "sweep"


@dataclass
class TableRow:
    key: str
    label: str
    status: str  # ok | failed | missing | partial
    n: int = 0
    iou: list[float] = field(default_factory=list)
    miou: list[float] = field(default_factory=list)
    rayiou: list[float] = field(default_factory=list)
    per_class: list[list[float]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    paper_iou: float | None = None
    paper_miou: float | None = None
    paper_per_class: tuple[float, ...] | None = None
    seeds: list[int | None] = field(default_factory=list)  # of the scored jobs, in job order
    jobs: list[JobResult] = field(default_factory=list)  # every job of the row
    reference: bool = False
    cmp_iou: Comparison | None = None
    cmp_miou: Comparison | None = None


def _pct(x: float) -> float:
    """``metrics.json`` holds fractions in [0, 1]; tables show percentages like the paper."""
    return 100.0 * float(x)


def _per_class(metrics: dict, labels: LabelSpec) -> list[float] | None:
    pc = metrics.get("per_class_iou")
    names = labels.scored_names
    if isinstance(pc, dict):
        return [float(pc.get(c, math.nan)) for c in names]
    if isinstance(pc, list) and len(pc) == len(names):
        return [float(v) for v in pc]
    return None


def _describe(job: JobResult, keys: list[str]) -> str:
    """``job 3 (adapter=dpt seed=1)``: the job and what sets it apart in its sweep."""
    params = job.params
    parts = [f"{k}={params[k]}" for k in keys if k in params]
    if job.seed is not None and "seed" not in keys:
        parts.append(f"seed={job.seed}")
    return f"{job.name} ({' '.join(parts)})" if parts else job.name


def build_rows(results: list[JobResult], table: PaperTable, labels: LabelSpec, paper: bool = True,
               row_of: Callable[[JobResult], tuple[str, str]] | None = None,
               keys: list[str] | None = None) -> list[TableRow]:
    """One :class:`TableRow` per paper row (paper order), then rows the paper does not have; per-class IoU over
    ``labels``' scored classes; the paper's numbers when ``paper`` (the sweep's dataset is the paper's).

    ``row_of(job) -> (key, label)`` places a job (default: its ``report.row``); ``keys`` are the sweep's swept
    override keys, which name a job in the problems."""
    keys = keys or []
    rows = {r.key: TableRow(r.key, r.label, "missing", paper_iou=r.iou if paper else None,
                            paper_miou=r.miou if paper else None, paper_per_class=r.per_class if paper else None)
            for r in table.rows}
    for job in results:
        if job.table not in (None, table.name) and table.name != ADHOC:
            continue
        key, label = row_of(job) if row_of else (job.row or job.name, job.row or job.name)
        row = rows.setdefault(key, TableRow(key, label, "missing"))
        row.jobs.append(job)
        if job.scored:
            m = job.metrics
            row.iou.append(_pct(m["sc_iou"]))
            row.miou.append(_pct(m["ssc_miou"]))
            if isinstance(m.get("rayiou"), (int, float)):
                row.rayiou.append(_pct(m["rayiou"]))
            pc = _per_class(m, labels)
            if pc is not None:
                row.per_class.append([_pct(v) for v in pc])
            row.seeds.append(job.seed)
            row.n += 1
        else:
            row.errors.append(f"{_describe(job, keys)}: {job.status}" + (f" ({job.error})" if job.error else ""))
    for row in rows.values():
        if row.n and row.errors:
            row.status = "partial"
        elif row.n:
            row.status = "ok"
        elif row.errors:
            row.status = "failed" if any("failed" in e for e in row.errors) else "missing"
    return list(rows.values())


def _find_row(rows: list[TableRow], wanted: str) -> TableRow | None:
    """The row ``wanted`` names: its key, its label, or (a row keyed ``adapter=hgfa``) the value(s) alone."""
    for match in (lambda r: r.key == wanted, lambda r: r.label == wanted,
                  lambda r: " ".join(p.partition("=")[2] for p in r.key.split()) == wanted):
        found = [r for r in rows if match(r)]
        if len(found) == 1:
            return found[0]
    return None


def compare_rows(rows: list[TableRow], reference: str | None, keys: list[str] | None = None) -> list[str]:
    """Mark the reference row, compare every other row with it; returns the table's problems (bad input that the
    report states: a missing reference, seeds twice in a row, rows of different n)."""
    problems = []
    keys = keys or []
    for row in rows:  # a seed twice in one row: the jobs are no independent draws
        counts = Counter(s for s in row.seeds if s is not None)
        for seed, count in sorted(counts.items()):
            if count < 2:
                continue
            jobs = [j for j in row.jobs if j.scored and j.seed == seed]
            differ = sorted({k for j in jobs for k, v in j.params.items()
                             if k != "seed" and any(o.params.get(k) != v for o in jobs)})
            why = (f"they differ in {', '.join(differ)}, which the row key does not tell apart" if differ
                   else "the same run repeated")
            problems.append(f"{row.label}: seed {seed} occurs in {count} jobs ({', '.join(j.name for j in jobs)}; "
                            f"{why}): not independent seeds, yet the row's n, mean ± std and tests count each")
    scored = [r for r in rows if r.n]
    if len({r.n for r in scored}) > 1:
        every = {s for r in scored for s in r.seeds if s is not None}
        parts = []
        for r in scored:
            lacks = sorted(every - set(r.seeds))
            parts.append(f"{r.label} n={r.n}" + (f" (no seed {', '.join(map(str, lacks))})" if lacks else ""))
        problems.append("rows have different n: " + "; ".join(parts) + " (failed or unfinished jobs; a row with "
                        "fewer seeds compares with less power)")
    if reference is None or len(rows) < 2:
        return problems
    ref = _find_row(rows, reference)
    if ref is None:
        problems.append(f"reference row {reference!r} is not in this sweep (rows: "
                        f"{', '.join(r.key for r in rows)}): no differences computed; pick one with --reference ROW "
                        "or report.reference=ROW")
        return problems
    ref.reference = True
    if not ref.n:
        problems.append(f"the reference row {ref.label} ({ref.key}) has no finished job ({ref.status}): no "
                        "differences computed; rerun its jobs, or compare with another row: --reference ROW")
        return problems
    from .stats import compare

    for row in rows:
        if row is not ref and row.n:
            row.cmp_iou, row.cmp_miou = compare(row.iou, ref.iou), compare(row.miou, ref.miou)
    return problems
