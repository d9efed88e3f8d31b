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

:mod:`vg3s.report.rows` builds and compares the rows, :mod:`vg3s.report.render` writes them out; this module
lays out a sweep and re-exports their public names.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from pathlib import Path

from vg3s.data.labels import LabelSpec
from vg3s.fileio import atomic_write_bytes

from .collect import JobResult, SweepError, swept_keys
from .paper import TABLES, PaperTable, get_table
from .render import chart, markdown_table, render_csv, render_markdown
from .rows import ADHOC, TableRow, build_rows, compare_rows

__all__ = ["TableRow", "build_rows", "compare_rows", "render_markdown", "render_csv", "write_report",
           "markdown_table", "adhoc_table", "SweepError", "ADHOC"]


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
                 preset: str | None = None, reference: str | None = None,
                 out_dir: str | Path | None = None) -> dict[str, Path]:
    """Write ``table.md``, ``table.csv`` and ``table.png`` (plus ``table_<dataset>.png`` per further dataset) into
    ``out_dir`` (default: ``sweep_dir``); returns their paths (``md``, ``csv``, ``png``, ``png:<dataset>``).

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
    out = Path(out_dir) if out_dir is not None else sweep_dir
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / "table.md", "csv": out / "table.csv", "png": out / "table.png"}
    atomic_write_bytes(paths["md"], md.encode())
    atomic_write_bytes(paths["csv"], render_csv(groups, table).encode())
    for i, (d, _, rows) in enumerate(groups):
        path = paths["png"] if i == 0 else out / f"table_{d}.png"
        paths[f"png:{d}"] = path
        chart(rows, table, path)
    return paths
