"""``python -m vg3s report`` on fixture sweep directories (complete, failed, missing and partial jobs)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from vg3s.data.nuscenes import SURROUNDOCC_LABELS
from vg3s.report.collect import collect
from vg3s.report.paper import TABLES
from vg3s.report.tables import build_rows, write_report

CLASS_NAMES = SURROUNDOCC_LABELS.scored_names


def _job(sweep: Path, num: int, adapter: str, metrics: dict | None, report_row: str | None = None) -> None:
    d = sweep / str(num)
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"adapter={adapter}", "+experiment=table4"]))
    cfg = {"report": {"table": "table4", "row": report_row or "${hydra:runtime.choices.adapter}"}}
    (d / ".hydra" / "config.yaml").write_text(yaml.safe_dump(cfg))
    (d / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": {"runtime": {"choices": {"adapter": adapter}}}}))
    if metrics is not None:
        (d / "metrics.json").write_text(json.dumps(metrics))


def _ok(iou: float, miou: float, row: str) -> dict:
    return {"status": "ok", "sc_iou": iou, "ssc_miou": miou, "preset": "demo",
            "per_class_iou": {c: 0.1 for c in CLASS_NAMES}, "report": {"table": "table4", "row": row}}


@pytest.fixture
def sweep(tmp_path):
    _job(tmp_path, 0, "hgfa", _ok(0.40, 0.20, "hgfa"))
    _job(tmp_path, 1, "hgfa_no_gatf", {"status": "failed", "error": "RuntimeError: boom", "preset": "demo",
                                       "report": {"table": "table4", "row": "hgfa_no_gatf"}})
    _job(tmp_path, 2, "hgfa_no_tatr", None)  # killed before writing metrics: row from the saved Hydra config
    # hgfa_no_lsfp never launched (partial sweep); a second seed of hgfa
    _job(tmp_path, 3, "hgfa", _ok(0.30, 0.10, "hgfa"))
    return tmp_path


def test_collect_reads_status_and_rows(sweep):
    jobs = collect(sweep)
    assert [(j.num, j.status, j.row) for j in jobs] == [
        (0, "ok", "hgfa"), (1, "failed", "hgfa_no_gatf"), (2, "missing", "hgfa_no_tatr"), (3, "ok", "hgfa")]


def test_rows_follow_paper_order_with_seeds_averaged(sweep):
    rows = build_rows(collect(sweep), TABLES["table4"], SURROUNDOCC_LABELS)
    assert [(r.key, r.status, r.n) for r in rows] == [
        ("hgfa", "ok", 2), ("hgfa_no_gatf", "failed", 0), ("hgfa_no_tatr", "missing", 0),
        ("hgfa_no_lsfp", "missing", 0)]
    assert rows[0].iou == pytest.approx([40.0, 30.0]) and rows[0].paper_iou == 33.29


def test_written_tables(sweep):
    paths = write_report(sweep, collect(sweep))
    md = paths["md"].read_text()
    assert "| VG3S-base | ok | 2 | – | 35.00 ± 7.07 | 15.00 ± 7.07 | 33.29 | 21.10 |" in md  # no other row to compare
    assert "| w/o GATF | failed | 0 |" in md and "RuntimeError: boom" in md
    assert "| w/o LSFP | missing |" in md and "not comparable" in md
    with paths["csv"].open() as f:
        rows = list(csv.DictReader(f))
    assert [r["key"] for r in rows] == ["hgfa", "hgfa_no_gatf", "hgfa_no_tatr", "hgfa_no_lsfp"]
    assert float(rows[0]["sc_iou_mean"]) == pytest.approx(35.0)
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_table1_has_per_class_columns_and_paper_row(tmp_path):
    _job(tmp_path, 0, "hgfa", {**_ok(0.5, 0.25, "dvgt"), "report": {"table": "table1", "row": "dvgt"}})
    md = write_report(tmp_path, collect(tmp_path))["md"].read_text()
    header = next(line for line in md.splitlines() if line.startswith("| Method"))
    assert all(c in header for c in SURROUNDOCC_LABELS.column_names)
    assert "| VG3S (Ours) (paper) |" in md and "42.42" in md


def test_cli(sweep):
    out = subprocess.run([sys.executable, "-m", "vg3s", "report", str(sweep)], capture_output=True, text=True,
                         check=False, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "Table 4" in out.stdout and (sweep / "table.md").is_file()


def test_cli_out_writes_elsewhere_against_another_reference(sweep, tmp_path, capsys):
    from vg3s.report.cli import main

    _job(sweep, 4, "hgfa_no_lsfp", _ok(0.20, 0.05, "hgfa_no_lsfp"))
    _job(sweep, 5, "hgfa_no_lsfp", _ok(0.24, 0.07, "hgfa_no_lsfp"))
    out = tmp_path / "against-lsfp"
    assert main([str(sweep), "--reference", "hgfa_no_lsfp", "--out", str(out)]) == 0
    assert not (sweep / "table.md").exists()  # the sweep's own report is left as it was
    md = (out / "table.md").read_text()
    assert "reference row **w/o LSFP**" in md and (out / "table.csv").is_file() and (out / "table.png").is_file()
    assert "| w/o LSFP | ok | 2 | – | 22.00 ± 2.83 | 6.00 ± 1.41 | reference |" in md
    assert str(out / "table.md") in capsys.readouterr().out


def test_cli_on_an_empty_directory(tmp_path):
    out = subprocess.run([sys.executable, "-m", "vg3s", "report", str(tmp_path)], capture_output=True, text=True,
                         check=False, timeout=120)
    assert out.returncode == 2 and "no Hydra job directories" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
