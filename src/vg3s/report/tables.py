"""Lay a sweep's results out like the paper's tables: ``table.md``, ``table.csv`` and a PNG chart.

Rows follow the paper's order; several jobs on one row (seeds) are averaged and their spread is
shown as ``mean ± std``. Rows the paper has but the sweep lacks are marked ``missing``; jobs that
failed are marked ``failed`` with their error. The paper's numbers stand in adjacent columns.

A sweep over datasets (``--multirun data=nuscenes,occ3d_nuscenes``) gets one table per dataset, each with that
dataset's classes (its :class:`~vg3s.data.labels.LabelSpec`) and metrics (RayIoU for Occ3D); the paper's numbers
stand only beside datasets with the paper's label set (nuScenes-SurroundOcc: ``nuscenes`` and ``synthetic``). The
CSV has a ``dataset`` column; the charts are ``table.png`` (the first dataset) and ``table_<dataset>.png``.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

from vg3s.data.labels import LabelSpec
from vg3s.fileio import atomic_write_bytes

from .collect import JobResult
from .paper import PaperTable, get_table

__all__ = ["TableRow", "build_rows", "render_markdown", "render_csv", "write_report"]

DEMO_NOTE = ("Demo-scale numbers (synthetic data, tiny models, minutes of CPU training) are not comparable "
             "with the paper's nuScenes numbers; they only show the pipeline runs and how variants rank here.")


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


def _pct(x: float) -> float:
    """``metrics.json`` holds fractions in [0, 1]; tables show percentages like the paper."""
    return 100.0 * float(x)


def _per_class(metrics: dict, labels: LabelSpec) -> list[float] | None:
    """Per-class IoUs (fractions) in ``labels``' order; NaN for a class the job's ground truth lacked (its value is
    the benchmark's convention, shown as "–") or that ``metrics.json`` stores as null."""
    pc = metrics.get("per_class_iou")
    names = labels.scored_names
    if isinstance(pc, dict):
        absent = set(metrics.get("absent_classes") or ())
        return [math.nan if c in absent or pc.get(c) is None else pc[c] for c in names]
    if isinstance(pc, list) and len(pc) == len(names):
        return list(pc)
    return None


def build_rows(results: list[JobResult], table: PaperTable, labels: LabelSpec, paper: bool = True) -> list[TableRow]:
    """One :class:`TableRow` per paper row (paper order), then rows the paper does not have; per-class IoU over
    ``labels``' scored classes; the paper's numbers when ``paper`` (the sweep's dataset is the paper's)."""
    rows = {r.key: TableRow(r.key, r.label, "missing", paper_iou=r.iou if paper else None,
                            paper_miou=r.miou if paper else None, paper_per_class=r.per_class if paper else None)
            for r in table.rows}
    for job in results:
        if job.table not in (None, table.name):
            continue
        key = job.row or f"job {job.num}"
        row = rows.setdefault(key, TableRow(key, key, "missing"))
        if job.status == "ok" and "sc_iou" in job.metrics:
            row.iou.append(_pct(job.metrics["sc_iou"]))
            row.miou.append(_pct(job.metrics["ssc_miou"]))
            if "rayiou" in job.metrics:
                row.rayiou.append(_pct(job.metrics["rayiou"]))
            pc = _per_class(job.metrics, labels)
            if pc is not None:
                row.per_class.append([_pct(v) for v in pc])
            row.n += 1
        else:
            row.errors.append(f"job {job.num}: {job.status}" + (f" ({job.error})" if job.error else ""))
    for row in rows.values():
        if row.n and row.errors:
            row.status = "partial"
        elif row.n:
            row.status = "ok"
        elif row.errors:
            row.status = "failed" if any("failed" in e for e in row.errors) else "missing"
    return list(rows.values())


def _fmt(values: list[float]) -> str:
    values = [v for v in values if not math.isnan(v)]  # NaN: no measurement (an absent class)
    if not values:
        return "–"
    mean = sum(values) / len(values)
    if len(values) == 1:
        return f"{mean:.2f}"
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
    return f"{mean:.2f} ± {std:.2f}"


def _mean(values: list[float]) -> str:
    return f"{sum(values) / len(values):.4f}" if values else ""


def _paper(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def markdown_table(head: list[str], rows: list[list[str]], center: bool = False) -> list[str]:
    """The lines of a Markdown table (columns after the first centred when ``center``)."""
    rule = "|" + "|".join(["---"] + [":---:" if center else "---"] * (len(head) - 1)) + "|"
    return ["| " + " | ".join(head) + " |", rule, *("| " + " | ".join(r) + " |" for r in rows)]


def render_markdown(rows: list[TableRow], table: PaperTable, labels: LabelSpec, preset: str | None = None,
                    dataset: str | None = None) -> str:
    """The Markdown table of one dataset's rows (``dataset`` named in the heading when given)."""
    lines = [f"# {table.title}" + (f" -- data={dataset} ({labels.name})" if dataset else ""), ""]
    if preset != "paper":
        lines += [f"> {DEMO_NOTE}", ""]
    ray = any(r.rayiou for r in rows)
    head = ["Method", "status", "n", "SC IoU", "SSC mIoU", *(["RayIoU"] if ray else []), "paper IoU", "paper mIoU"]
    if table.per_class:
        head += list(labels.column_names)
    body = []
    for r in rows:
        cells = [r.label, r.status, str(r.n), _fmt(r.iou), _fmt(r.miou), *([_fmt(r.rayiou)] if ray else []),
                 _paper(r.paper_iou), _paper(r.paper_miou)]
        if table.per_class:
            cells += [_fmt([pc[i] for pc in r.per_class]) for i in range(len(labels.scored_labels))]
        body.append(cells)
        if table.per_class and r.paper_per_class:
            paper = [f"{r.label} (paper)", "", "", _paper(r.paper_iou), _paper(r.paper_miou), *([""] if ray else []),
                     "", ""]
            body.append(paper + [f"{v:.2f}" for v in r.paper_per_class])
    lines += markdown_table(head, body)
    errors = [f"- {r.label}: {e}" for r in rows for e in r.errors]
    if errors:
        lines += ["", "Problems:", *errors]
    return "\n".join(lines) + "\n"


def render_csv(groups: list[tuple[str, LabelSpec, list[TableRow]]], table: PaperTable) -> str:
    """One CSV over every dataset's rows (a ``dataset`` column; per-class columns of every dataset's classes)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    head = ["dataset", "key", "method", "status", "n", "sc_iou_mean", "ssc_miou_mean", "rayiou_mean", "paper_sc_iou",
            "paper_ssc_miou"]
    classes = list(dict.fromkeys(c for _, labels, _ in groups for c in labels.scored_names)) if table.per_class else []
    w.writerow(head + [f"iou_{c}" for c in classes])
    for dataset, labels, rows in groups:
        names = list(labels.scored_names)
        for r in rows:
            out = [dataset, r.key, r.label, r.status, r.n, _mean(r.iou), _mean(r.miou), _mean(r.rayiou),
                   r.paper_iou or "", r.paper_miou or ""]
            out += [_mean([pc[names.index(c)] for pc in r.per_class]) if c in names else "" for c in classes]
            w.writerow(out)
    return buf.getvalue()


def _chart(rows: list[TableRow], table: PaperTable, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [r.label for r in rows]
    x = range(len(rows))
    fig, axes = plt.subplots(1, 2, figsize=(max(6, 1.4 * len(rows) + 2), 3.6), constrained_layout=True)
    for ax, metric, paper, title in ((axes[0], "iou", "paper_iou", "SC IoU (%)"),
                                     (axes[1], "miou", "paper_miou", "SSC mIoU (%)")):
        vals = [sum(getattr(r, metric)) / len(getattr(r, metric)) if getattr(r, metric) else 0.0 for r in rows]
        ax.bar([i - 0.2 for i in x], vals, 0.4, label="this run", color="#3b7dd8")
        ax.bar([i + 0.2 for i in x], [getattr(r, paper) or 0.0 for r in rows], 0.4, label="paper", color="#bbbbbb")
        for i, r in enumerate(rows):
            if r.status in ("missing", "failed"):
                ax.text(i - 0.2, 0.5, r.status, rotation=90, ha="center", va="bottom", fontsize=7, color="#b00")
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

    return to_data_config({"name": dataset}).label_spec()


def write_report(sweep_dir: str | Path, results: list[JobResult], table_name: str | None = None,
                 preset: str | None = None) -> dict[str, Path]:
    """Write ``table.md``, ``table.csv`` and ``table.png`` (plus ``table_<dataset>.png`` per further dataset) into
    ``sweep_dir``; returns their paths (``md``, ``csv``, ``png``, ``png:<dataset>``)."""
    sweep_dir = Path(sweep_dir)
    names = {r.table for r in results if r.table}
    if table_name is None:
        if len(names) != 1:
            raise ValueError(f"cannot tell which paper table {sweep_dir} belongs to (found {sorted(names) or 'none'}); "
                             "pass --table NAME")
        table_name = names.pop()
    table = get_table(table_name)
    if preset is None:
        presets = {r.metrics.get("preset") for r in results if r.metrics.get("preset")}
        preset = presets.pop() if len(presets) == 1 else None
    by_dataset: dict[str, list[JobResult]] = {}
    for r in results:
        by_dataset.setdefault(r.dataset or table.dataset, []).append(r)
    order = sorted(by_dataset, key=lambda d: (d != table.dataset, d)) or [table.dataset]
    groups = []
    paper_labels = _labels_of(table.dataset).name
    for d in order:
        labels = _labels_of(d)  # the paper's numbers beside its label set (nuScenes, and the synthetic data in it)
        rows = build_rows(by_dataset.get(d, []), table, labels, paper=labels.name == paper_labels)
        groups.append((d, labels, rows))
    several = len(groups) > 1
    md = "\n".join(render_markdown(rows, table, labels, preset, d if several else None) for d, labels, rows in groups)
    paths = {"md": sweep_dir / "table.md", "csv": sweep_dir / "table.csv", "png": sweep_dir / "table.png"}
    atomic_write_bytes(paths["md"], md.encode())
    atomic_write_bytes(paths["csv"], render_csv(groups, table).encode())
    for i, (d, _, rows) in enumerate(groups):
        path = paths["png"] if i == 0 else sweep_dir / f"table_{d}.png"
        paths[f"png:{d}"] = path
        _chart(rows, table, path)
    return paths
