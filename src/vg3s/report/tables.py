"""Lay a sweep's results out as a table: ``table.md``, ``table.csv`` and a PNG chart.

A sweep of an ``+experiment=`` preset is laid out like the paper's table (rows in the paper's order, the
paper's numbers in adjacent columns); any other sweep gets one row per combination of the overrides that differ
between its jobs (``adapter=meanpool``), :func:`vg3s.report.collect.swept_keys`. Either way ``seed`` is no row
key: the jobs of a row are its seeds, and each row shows n, mean ± sample std of SC IoU and mIoU and, against
the reference row, the difference with its 95 % confidence interval and Welch's t-test p-value
(:mod:`vg3s.report.stats`), the resolved ones (p < 0.05) marked ``*``. A row of one seed says "no spread".

The reference row: ``--reference`` / ``report.reference=ROW`` when given, else the paper table's
(:attr:`vg3s.report.paper.PaperTable.reference`), else (an ad-hoc sweep) the first row.

Bad input is reported under "Problems" and the rest is still written: rows the paper has but the sweep lacks
(``missing``), failed or killed jobs (``failed`` / ``partial``), a seed that occurs twice in a row, rows with
different n, a reference row without results, jobs of another table.

A sweep over datasets (``--multirun data=nuscenes,occ3d_nuscenes``) gets one table per dataset, each with that
dataset's classes (its :class:`~vg3s.data.labels.LabelSpec`) and metrics (RayIoU for Occ3D); the paper's numbers
stand only beside datasets with the paper's label set (nuScenes-SurroundOcc: ``nuscenes`` and ``synthetic``). The
CSV has a ``dataset`` column; the charts are ``table.png`` (the first dataset) and ``table_<dataset>.png``.
"""

from __future__ import annotations

import csv
import io
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from vg3s.data.labels import LabelSpec
from vg3s.fileio import atomic_write_bytes

from .collect import JobResult, SweepError, swept_keys
from .paper import TABLES, PaperTable, get_table
from .stats import ALPHA, Comparison, summarize

__all__ = ["TableRow", "build_rows", "compare_rows", "render_markdown", "render_csv", "write_report",
           "markdown_table", "adhoc_table", "SweepError"]

DEMO_NOTE = ("Demo-scale numbers (synthetic data, tiny models, minutes of CPU training) are not comparable "
             "with the paper's nuScenes numbers; they only show the pipeline runs and how variants rank here.")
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


def _fmt(values: list[float], note: bool = True) -> str:
    s = summarize(values)
    if not s.n:
        return "–"
    if not s.spread:
        return f"{s.mean:.2f} (no spread)" if note else f"{s.mean:.2f}"
    return f"{s.mean:.2f} ± {s.std:.2f}"


def _fmt_diff(c: Comparison | None, row: TableRow) -> tuple[str, str]:
    """The ``Δ [95 % CI]`` and ``p`` cells of a row."""
    if row.reference:
        return "reference", ""
    if c is None:
        return "–", "–"
    if not c.spread:
        return f"{c.diff:+.2f} (no spread)", "–"
    p = f"{c.p:.3f}" if c.p >= 0.001 else f"{c.p:.1e}"
    return f"{c.diff:+.2f} [{c.low:+.2f}, {c.high:+.2f}]", p + (" *" if c.resolved else "")


def _mean(values: list[float]) -> str:
    return f"{sum(values) / len(values):.4f}" if values else ""


def _num(x: float | None, digits: int = 4) -> str:
    return "" if x is None else f"{x:.{digits}f}"


def _paper(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def markdown_table(head: list[str], rows: list[list[str]], center: bool = False) -> list[str]:
    """The lines of a Markdown table (columns after the first centred when ``center``)."""
    rule = "|" + "|".join(["---"] + [":---:" if center else "---"] * (len(head) - 1)) + "|"
    return ["| " + " | ".join(head) + " |", rule, *("| " + " | ".join(r) + " |" for r in rows)]


def _seeds(row: TableRow) -> str:
    if not any(s is not None for s in row.seeds):
        return "–"
    return ",".join("?" if s is None else str(s) for s in row.seeds)


def _has_paper(table: PaperTable) -> bool:
    return bool(table.rows)


def render_markdown(rows: list[TableRow], table: PaperTable, labels: LabelSpec, preset: str | None = None,
                    dataset: str | None = None, problems: list[str] | None = None,
                    notes: list[str] | None = None) -> str:
    """The Markdown table of one dataset's rows (``dataset`` named in the heading when given)."""
    lines = [f"# {table.title}" + (f" -- data={dataset} ({labels.name})" if dataset else ""), ""]
    if preset != "paper":
        lines += [f"> {DEMO_NOTE}", ""]
    ref = next((r for r in rows if r.reference), None)
    compared = ref is not None and ref.n > 0 and any(r.n and not r.reference for r in rows)
    for note in notes or []:
        lines += [f"> {note}", ""]
    lines += ["> n: finished seeds per row; mean ± sample std over them (n = 1: no spread)." + (
        f" Δ: the row minus the reference row **{ref.label}**, with its 95 % confidence interval "
        "(Welch–Satterthwaite df) and the p-value of Welch's t-test (scipy.stats.ttest_ind, equal_var=False); "
        f"`*`: resolved, p < {ALPHA:g}. A row or reference of one seed has no spread: no interval, no test."
        if compared else ""), ""]
    ray = any(r.rayiou for r in rows)
    paper = _has_paper(table)
    head = ["Method", "status", "n", "seeds", "SC IoU", "SSC mIoU", *(["RayIoU"] if ray else [])]
    if compared:
        head += ["Δ SC IoU [95 % CI]", "p (SC IoU)", "Δ mIoU [95 % CI]", "p (mIoU)"]
    if paper:
        head += ["paper IoU", "paper mIoU"]
    if table.per_class:
        head += list(labels.column_names)
    body = []
    for r in rows:
        cells = [r.label, r.status, str(r.n), _seeds(r), _fmt(r.iou), _fmt(r.miou),
                 *([_fmt(r.rayiou)] if ray else [])]
        if compared:
            cells += [*_fmt_diff(r.cmp_iou, r), *_fmt_diff(r.cmp_miou, r)]
        if paper:
            cells += [_paper(r.paper_iou), _paper(r.paper_miou)]
        if table.per_class:
            cells += [_fmt([pc[i] for pc in r.per_class], note=False) for i in range(len(labels.scored_labels))]
        body.append(cells)
        if table.per_class and r.paper_per_class:
            row = [f"{r.label} (paper)", "", "", "", _paper(r.paper_iou), _paper(r.paper_miou),
                   *([""] if ray else []), *([""] * 4 if compared else []), "", ""]
            body.append(row + [f"{v:.2f}" for v in r.paper_per_class])
    lines += markdown_table(head, body)
    errors = [f"- {r.label}: {e}" for r in rows for e in r.errors] + [f"- {p}" for p in problems or []]
    if errors:
        lines += ["", "Problems:", *errors]
    return "\n".join(lines) + "\n"


def render_csv(groups: list[tuple[str, LabelSpec, list[TableRow]]], table: PaperTable) -> str:
    """One CSV over every dataset's rows (a ``dataset`` column; per-class columns of every dataset's classes).

    Means and standard deviations in %, differences to the reference row with their 95 % interval and Welch's
    p (empty where there is no spread); ``reference`` is 1 on the reference row."""
    buf = io.StringIO()
    w = csv.writer(buf)
    head = ["dataset", "key", "method", "status", "n", "seeds", "sc_iou_mean", "sc_iou_std", "ssc_miou_mean",
            "ssc_miou_std", "rayiou_mean", "reference", "d_sc_iou", "d_sc_iou_ci_low", "d_sc_iou_ci_high", "p_sc_iou",
            "d_ssc_miou", "d_ssc_miou_ci_low", "d_ssc_miou_ci_high", "p_ssc_miou", "paper_sc_iou", "paper_ssc_miou"]
    classes = list(dict.fromkeys(c for _, labels, _ in groups for c in labels.scored_names)) if table.per_class else []
    w.writerow(head + [f"iou_{c}" for c in classes])
    for dataset, labels, rows in groups:
        names = list(labels.scored_names)
        for r in rows:
            iou, miou = summarize(r.iou), summarize(r.miou)
            out = [dataset, r.key, r.label, r.status, r.n, " ".join("" if s is None else str(s) for s in r.seeds),
                   _mean(r.iou), _num(iou.std), _mean(r.miou), _num(miou.std), _mean(r.rayiou), int(r.reference)]
            for c in (r.cmp_iou, r.cmp_miou):
                out += ["", "", "", ""] if c is None else [_num(c.diff), _num(c.low), _num(c.high), _num(c.p, 6)]
            out += [r.paper_iou or "", r.paper_miou or ""]
            out += [_mean([pc[names.index(c)] for pc in r.per_class]) if c in names else "" for c in classes]
            w.writerow(out)
    return buf.getvalue()


def _chart(rows: list[TableRow], table: PaperTable, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [r.label for r in rows]
    x = range(len(rows))
    paper = _has_paper(table)
    width = 0.4 if paper else 0.6
    fig, axes = plt.subplots(1, 2, figsize=(max(6, 1.4 * len(rows) + 2), 3.6), constrained_layout=True)
    for ax, metric, paper_key, title in ((axes[0], "iou", "paper_iou", "SC IoU (%)"),
                                         (axes[1], "miou", "paper_miou", "SSC mIoU (%)")):
        stats = [summarize(getattr(r, metric)) for r in rows]
        vals = [s.mean or 0.0 for s in stats]
        err = [s.std or 0.0 for s in stats]
        pos = [i - 0.2 for i in x] if paper else list(x)
        ax.bar(pos, vals, width, yerr=err, capsize=3, label="this sweep (mean ± std)", color="#3b7dd8")
        if paper:
            ax.bar([i + 0.2 for i in x], [getattr(r, paper_key) or 0.0 for r in rows], 0.4, label="paper",
                   color="#bbbbbb")
        for i, r in enumerate(rows):
            if r.status in ("missing", "failed"):
                ax.text(pos[i], 0.5, r.status, rotation=90, ha="center", va="bottom", fontsize=7, color="#b00")
        ax.set_xticks(list(x), labels, rotation=30, ha="right", fontsize=8)
        ax.set_title(title)
    axes[0].legend(fontsize=8)
    fig.suptitle(table.title, fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _labels_of(dataset: str) -> LabelSpec:
    from vg3s.data.configs import to_data_config

    try:
        return to_data_config({"name": dataset}).label_spec()
    except Exception:  # noqa: BLE001 - a dataset plugin no longer installed: the paper's label set names no class
        return to_data_config({"name": "synthetic"}).label_spec()


def adhoc_table(sweep_dir: Path, keys: list[str]) -> PaperTable:
    """The table of a sweep no preset laid out: no paper rows, titled by what was swept."""
    what = ", ".join(k for k in keys if k not in ("seed", "data")) or "seeds only"
    return PaperTable(ADHOC, f"Sweep over {what}", (), dataset="synthetic")


def _adhoc_row_of(results: list[JobResult], keys: list[str]) -> Callable[[JobResult], tuple[str, str]]:
    """Rows of an ad-hoc sweep: the job's values of the swept keys (``seed`` and ``data`` aside: the jobs of a
    row are its seeds, every dataset its own table); a sweep of seeds alone is one row named by its choices."""
    row_keys = [k for k in keys if k not in ("seed", "data")]
    constant = ("pipeline", "vfm", "adapter")

    def row_of(job: JobResult) -> tuple[str, str]:
        params = job.params
        parts = [f"{k}={params[k]}" for k in row_keys if k in params]
        if not parts:
            parts = [f"{k}={params[k]}" for k in constant if k in params] or ["all jobs"]
        key = " ".join(parts)
        return key, key

    return row_of


def _tables_of(results: list[JobResult]) -> dict[str | None, list[JobResult]]:
    out: dict[str | None, list[JobResult]] = {}
    for r in results:
        out.setdefault(r.table, []).append(r)
    return out


def _job_list(jobs: list[JobResult]) -> str:
    names = [j.name.removeprefix("job ") for j in jobs]
    return f"job{'s' if len(names) > 1 else ''} {', '.join(names[:6])}{' ...' if len(names) > 6 else ''}"


def write_report(sweep_dir: str | Path, results: list[JobResult], table_name: str | None = None,
                 preset: str | None = None, reference: str | None = None) -> dict[str, Path]:
    """Write ``table.md``, ``table.csv`` and ``table.png`` (plus ``table_<dataset>.png`` per further dataset) into
    ``sweep_dir``; returns their paths (``md``, ``csv``, ``png``, ``png:<dataset>``).

    ``table_name``: the paper table (default: the jobs' ``report.table``; none: an ad-hoc sweep, rows by its swept
    overrides); ``reference``: the reference row (default: the jobs' ``report.reference``, else the table's, else
    the first row). Raises :class:`~vg3s.report.collect.SweepError` for jobs of several tables without
    ``table_name``."""
    sweep_dir = Path(sweep_dir)
    by_table = _tables_of(results)
    named = {t: jobs for t, jobs in by_table.items() if t}
    problems: list[str] = []
    if table_name is None and len(named) > 1:
        found = "; ".join(f"{t}: {_job_list(j)}" for t, j in sorted(named.items()))
        raise SweepError(f"{sweep_dir} mixes jobs of several tables ({found}); report one with --table NAME")
    if table_name is None:
        table_name = next(iter(named), None)
    if table_name is not None and table_name not in TABLES and table_name != ADHOC:
        raise SweepError(f"the jobs of {sweep_dir} name table {table_name!r}, which vg3s does not know (tables: "
                         f"{', '.join(TABLES)}); pass --table NAME, or --table {ADHOC} for rows by the swept overrides")
    for other, jobs in sorted((t, j) for t, j in named.items() if t != table_name):
        problems.append(f"{_job_list(jobs)} belong to {other}, not {table_name}: left out (report them with "
                        f"--table {other})")
    if table_name is not None and table_name != ADHOC:
        results = [r for r in results if r.table in (None, table_name)]
    keys = swept_keys(sweep_dir, results)
    if table_name is None or table_name == ADHOC:
        table = adhoc_table(sweep_dir, keys)
        row_of = _adhoc_row_of(results, keys)
        shown = [k for k in keys if k not in ("seed", "data")]
        notes = [f"Rows: the overrides that differ between the sweep's jobs ({', '.join(shown) or 'none but seed'}), "
                 "seeds aggregated."]
    else:
        table = get_table(table_name)
        row_of = None
        notes = []
    if reference is None:
        refs = Counter(r.reference for r in results if r.reference)
        if len(refs) > 1:
            problems.append(f"the jobs name different report.reference rows ({', '.join(sorted(refs))}): compared "
                            f"with {refs.most_common(1)[0][0]!r}")
        reference = refs.most_common(1)[0][0] if refs else table.reference
    if preset is None:
        presets = {r.metrics.get("preset") for r in results if r.metrics.get("preset")}
        preset = presets.pop() if len(presets) == 1 else None
    by_dataset: dict[str, list[JobResult]] = {}
    for r in results:
        by_dataset.setdefault(r.dataset or table.dataset, []).append(r)
    order = sorted(by_dataset, key=lambda d: (d != table.dataset, d)) or [table.dataset]
    groups = []
    paper_labels = _labels_of(table.dataset).name
    mds = []
    several = len(order) > 1
    for d in order:
        labels = _labels_of(d)  # the paper's numbers beside its label set (nuScenes, and the synthetic data in it)
        rows = build_rows(by_dataset.get(d, []), table, labels, paper=labels.name == paper_labels, row_of=row_of,
                          keys=keys)
        ref = reference
        if ref is None and rows:  # an ad-hoc sweep: the first row
            ref = rows[0].key
            if len(rows) > 1:
                notes_d = [*notes, f"Reference: the first row, {ref} (report.reference=ROW or --reference ROW "
                                   "picks another)."]
            else:
                notes_d = notes
        else:
            notes_d = notes
        table_problems = compare_rows(rows, ref, keys)
        groups.append((d, labels, rows))
        mds.append(render_markdown(rows, table, labels, preset, d if several else None,
                                   problems=table_problems + problems, notes=notes_d))
    md = "\n".join(mds)
    paths = {"md": sweep_dir / "table.md", "csv": sweep_dir / "table.csv", "png": sweep_dir / "table.png"}
    atomic_write_bytes(paths["md"], md.encode())
    atomic_write_bytes(paths["csv"], render_csv(groups, table).encode())
    for i, (d, _, rows) in enumerate(groups):
        path = paths["png"] if i == 0 else sweep_dir / f"table_{d}.png"
        paths[f"png:{d}"] = path
        _chart(rows, table, path)
    return paths
