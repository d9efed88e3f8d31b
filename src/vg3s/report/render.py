"""Table rows as Markdown, CSV and a PNG chart."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from vg3s.data.labels import LabelSpec
from vg3s.fileio import atomic_write_bytes

from .paper import PaperTable
from .rows import TableRow
from .stats import ALPHA, POWER, Comparison, summarize

__all__ = ["render_markdown", "render_csv", "markdown_table", "chart", "DEMO_NOTE"]

DEMO_NOTE = ("Demo-scale numbers (synthetic data, tiny models, minutes of CPU training) are not comparable "
             "with the paper's nuScenes numbers; they only show the pipeline runs and how variants rank here.")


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
    if c.resolved:
        p += " *"
    else:
        p += f" (n={c.needed})" if c.needed is not None else " (n>1000)"
    return f"{c.diff:+.2f} [{c.low:+.2f}, {c.high:+.2f}]", p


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
        f"`*`: resolved, p < {ALPHA:g}; `(n=K)` beside an unresolved p: the seeds per row at which a true difference "
        f"of this size, at this spread, would be resolved with {POWER * 100:.0f} % power. A row or reference of one "
        "seed has no spread: no interval, no test."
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
    p (empty where there is no spread); ``reference`` is 1 on the reference row; ``n80_*`` the seeds per row for
    80 % power at the observed difference and spread (:func:`vg3s.report.stats.seeds_needed`)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    head = ["dataset", "key", "method", "status", "n", "seeds", "sc_iou_mean", "sc_iou_std", "ssc_miou_mean",
            "ssc_miou_std", "rayiou_mean", "reference", "d_sc_iou", "d_sc_iou_ci_low", "d_sc_iou_ci_high", "p_sc_iou",
            "d_ssc_miou", "d_ssc_miou_ci_low", "d_ssc_miou_ci_high", "p_ssc_miou", "paper_sc_iou", "paper_ssc_miou",
            "n80_sc_iou", "n80_ssc_miou"]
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
            out += ["" if c is None or c.needed is None else c.needed for c in (r.cmp_iou, r.cmp_miou)]
            out += [_mean([pc[names.index(c)] for pc in r.per_class]) if c in names else "" for c in classes]
            w.writerow(out)
    return buf.getvalue()


def chart(rows: list[TableRow], table: PaperTable, path: Path) -> None:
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
