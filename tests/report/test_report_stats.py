"""Sweep reports of any sweep, with seeds aggregated and Welch comparisons against the reference row.

The job directories are fabricated with the files the collector reads (``.hydra/{overrides,config,hydra}.yaml``,
``metrics.json``, the sweep's ``multirun.yaml``); the expected statistics are computed by hand below (means,
sample standard deviations, Welch-Satterthwaite df, and the t quantiles / tail areas integrated from the t density
outside vg3s), not by the code under test.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from vg3s.data.nuscenes import SURROUNDOCC_LABELS
from vg3s.report.collect import SweepError, collect, swept_keys
from vg3s.report.stats import compare, summarize
from vg3s.report.tables import write_report

CLASSES = SURROUNDOCC_LABELS.scored_names


def hydra_job(sweep: Path, num: int, overrides: list[str], seed: int = 0, metrics: dict | None = None,
              report: dict | None = None, choices: dict | None = None) -> Path:
    """A job directory as Hydra and the engine leave it (``metrics=None``: killed before writing metrics)."""
    d = sweep / str(num)
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    cfg = {"seed": seed, "task": "train", "data": {"name": "synthetic"},
           "report": report or {"table": None, "row": None, "reference": None}}
    (d / ".hydra" / "config.yaml").write_text(yaml.safe_dump(cfg))
    (d / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": {"runtime": {"choices": choices or {}}}}))
    if metrics is not None:
        (d / "metrics.json").write_text(json.dumps(metrics))
    return d


def ok(iou: float, miou: float, report: dict | None = None) -> dict:
    """An engine record; scores are fractions (the report shows %)."""
    return {"status": "ok", "task": "train", "sc_iou": iou / 100, "ssc_miou": miou / 100, "preset": "demo",
            "dataset": "synthetic", "per_class_iou": {c: 0.1 for c in CLASSES},
            "report": report or {"table": None, "row": None, "reference": None}}


def multirun_yaml(sweep: Path, task: list[str]) -> None:
    (sweep / "multirun.yaml").write_text(yaml.safe_dump({"hydra": {"overrides": {"task": task}}}))


# hand-computed: hgfa SC IoU 30, 32, 34 (mean 32, std 2); meanpool 38, 39, 40 (mean 39, std 1):
#   d = 7, se = sqrt(4/3 + 1/3) = 1.29099, df = (5/3)^2 / ((4/3)^2/2 + (1/3)^2/2) = 2.94118,
#   t_{0.975, 2.94118} = 3.21876 -> CI 7 -+ 4.15540 = [2.84460, 11.15540]; t = 5.42218, p = 0.012953 (resolved)
# mIoU hgfa 10, 11, 12 (mean 11, std 1); meanpool 10.5, 11.5, 13.5 (mean 11.8333, std 1.52753):
#   d = 0.83333, se = 1.05409, df = 3.44828, t_{0.975} = 2.96073 -> CI [-2.28755, 3.95422]; t = 0.79057, p = 0.47999;
#   pooled sd sqrt((1.52753^2 + 1) / 2) = 1.29099, effect 0.64550: 80 % power at n = 39 per row (the normal
#   approximation 2 (z_0.975 + z_0.8)^2 / 0.6455^2 = 37.7, plus about one for the t distribution)
SC = {"hgfa": (30, 32, 34), "meanpool": (38, 39, 40)}
MIOU = {"hgfa": (10, 11, 12), "meanpool": (10.5, 11.5, 13.5)}


@pytest.fixture
def adhoc(tmp_path):
    """``--multirun +vfm=vggt +adapter=hgfa,meanpool,dpt seed=0,1,2``: dpt ran seed 0 only (seed 1 failed, seed 2
    was killed)."""
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    multirun_yaml(sweep, ["+vfm=vggt", "+adapter=hgfa,meanpool,dpt", "seed=0,1,2", "train.max_steps=2"])
    num = 0
    for adapter in ("hgfa", "meanpool", "dpt"):
        for seed in range(3):
            overrides = ["+vfm=vggt", f"+adapter={adapter}", f"seed={seed}", "train.max_steps=2"]
            if adapter == "dpt":
                metrics = [ok(33.0, 12.0), {"status": "failed", "error": "RuntimeError: boom", "task": "train"},
                           None][seed]
            else:
                metrics = ok(SC[adapter][seed], MIOU[adapter][seed])
            hydra_job(sweep, num, overrides, seed, metrics)
            num += 1
    return sweep


def test_hand_computed_welch_statistics():
    s = summarize([38.0, 39.0, 40.0])
    assert (s.n, s.mean, s.std) == (3, 39.0, 1.0)
    c = compare([38.0, 39.0, 40.0], [30.0, 32.0, 34.0])
    assert c.diff == pytest.approx(7.0)
    assert c.df == pytest.approx(2.941176, rel=1e-6)
    assert (c.low, c.high) == (pytest.approx(2.844600, abs=1e-5), pytest.approx(11.155400, abs=1e-5))
    assert c.t == pytest.approx(5.422177, rel=1e-6) and c.p == pytest.approx(0.0129527, rel=1e-4) and c.resolved
    c = compare([10.5, 11.5, 13.5], [10.0, 11.0, 12.0])
    assert c.df == pytest.approx(3.448276, rel=1e-6) and c.p == pytest.approx(0.479987, rel=1e-4)
    assert (c.low, c.high) == (pytest.approx(-2.287551, abs=1e-5), pytest.approx(3.954217, abs=1e-5))
    assert not c.resolved and c.needed == 39
    one = compare([33.0], [30.0, 32.0, 34.0])  # n = 1: a difference of means, no spread, no test
    assert one.diff == pytest.approx(1.0) and not one.spread and one.p is None and one.low is None
    assert summarize([33.0]).std is None and compare([], [1.0, 2.0]) is None


def test_an_adhoc_sweep_gets_rows_by_its_swept_overrides_and_welch_columns(adhoc):
    jobs = collect(adhoc)
    assert swept_keys(adhoc, jobs) == ["adapter", "seed"]
    paths = write_report(adhoc, jobs)
    md = paths["md"].read_text()
    rows = {line.split(" | ")[0].lstrip("| "): line for line in md.splitlines() if line.startswith("| adapter=")}
    assert list(rows) == ["adapter=hgfa", "adapter=meanpool", "adapter=dpt"]  # the first row is the reference
    assert rows["adapter=hgfa"] == ("| adapter=hgfa | ok | 3 | 0,1,2 | 32.00 ± 2.00 | 11.00 ± 1.00 | reference |  | "
                                    "reference |  |")
    assert rows["adapter=meanpool"] == ("| adapter=meanpool | ok | 3 | 0,1,2 | 39.00 ± 1.00 | 11.83 ± 1.53 | "
                                        "+7.00 [+2.84, +11.16] | 0.013 * | +0.83 [-2.29, +3.95] | 0.480 (n=39) |")
    assert rows["adapter=dpt"] == ("| adapter=dpt | partial | 1 | 0 | 33.00 (no spread) | 12.00 (no spread) | "
                                   "+1.00 (no spread) | – | +1.00 (no spread) | – |")
    assert "± 0.00" not in md and "paper IoU" not in md and "reference row **adapter=hgfa**" in md
    assert "Reference: the first row, adapter=hgfa" in md and "Rows: the overrides that differ" in md
    # bad input is said, and the rest still written: the failed and the killed job, the rows' different n
    assert "- adapter=dpt: job 7 (adapter=dpt seed=1): failed (RuntimeError: boom)" in md
    assert "- adapter=dpt: job 8 (adapter=dpt seed=2): missing" in md
    assert "rows have different n: adapter=hgfa n=3; adapter=meanpool n=3; adapter=dpt n=1 (no seed 1, 2)" in md
    with paths["csv"].open() as f:
        table = {r["key"]: r for r in csv.DictReader(f)}
    mp = table["adapter=meanpool"]
    assert (mp["n"], mp["seeds"], mp["reference"]) == ("3", "0 1 2", "0") and table["adapter=hgfa"]["reference"] == "1"
    assert float(mp["sc_iou_std"]) == pytest.approx(1.0) and float(mp["d_sc_iou"]) == pytest.approx(7.0)
    assert float(mp["d_sc_iou_ci_low"]) == pytest.approx(2.8446, abs=1e-4)
    assert float(mp["p_ssc_miou"]) == pytest.approx(0.479987, rel=1e-4)
    assert (mp["n80_sc_iou"], mp["n80_ssc_miou"]) == ("3", "39") and table["adapter=dpt"]["n80_sc_iou"] == ""
    assert table["adapter=dpt"]["p_sc_iou"] == "" and table["adapter=dpt"]["sc_iou_std"] == ""
    assert paths["png"].read_bytes()[:4] == b"\x89PNG"


def test_the_reference_row_is_chosen_by_report_reference_or_the_command_line(adhoc):
    md = write_report(adhoc, collect(adhoc), reference="meanpool")["md"].read_text()  # a swept value alone names it
    assert "reference row **adapter=meanpool**" in md
    assert "| adapter=hgfa | ok | 3 | 0,1,2 | 32.00 ± 2.00 | 11.00 ± 1.00 | -7.00 [-11.16, -2.84] | 0.013 * |" in md
    for job in adhoc.iterdir():  # report.reference=meanpool on the sweep's command line: saved in every job
        if (job / "metrics.json").is_file():
            m = json.loads((job / "metrics.json").read_text())
            m["report"] = {"table": None, "row": None, "reference": "adapter=meanpool"}
            (job / "metrics.json").write_text(json.dumps(m))
    assert "reference row **adapter=meanpool**" in write_report(adhoc, collect(adhoc))["md"].read_text()
    md = write_report(adhoc, collect(adhoc), reference="nope")["md"].read_text()
    assert "reference row 'nope' is not in this sweep" in md and "| adapter=meanpool | ok | 3 |" in md


def test_a_partial_adhoc_sweep_names_its_rows_from_the_sweeps_command_line(tmp_path):
    """Only the hgfa jobs have started: nothing differs between them, multirun.yaml says adapter was swept."""
    multirun_yaml(tmp_path, ["+vfm=vggt", "+adapter=hgfa,meanpool", "seed=0,1"])
    for seed in range(2):
        hydra_job(tmp_path, seed, ["+vfm=vggt", "+adapter=hgfa", f"seed={seed}"], seed, ok(30.0 + seed, 10.0))
    md = write_report(tmp_path, collect(tmp_path))["md"].read_text()
    assert "| adapter=hgfa | ok | 2 | 0,1 | 30.50 ± 0.71 | 10.00 ± 0.00 |" in md
    # a sweep of seeds alone: one row, named by its choices
    other = tmp_path / "seeds"
    for seed in range(2):
        hydra_job(other, seed, ["+vfm=vggt", "+adapter=hgfa", f"seed={seed}"], seed, ok(30.0, 10.0 + seed))
    assert "| vfm=vggt adapter=hgfa | ok | 2 | 0,1 |" in write_report(other, collect(other))["md"].read_text()


PRESET_ROWS = {  # table: (report.row of each job, the reference row's label)
    "table2": (["resnet101", "dinov2", "vggt"], "GaussianFormer-2"),
    "table3": (["hgfa", "dpt"], "VG3S-base"),
    "table4": (["hgfa", "hgfa_no_gatf"], "VG3S-base"),
    "table5": (["K=1", "K=3", "K=4", "K=6"], "K = 4"),
}


@pytest.mark.parametrize("table", sorted(PRESET_ROWS))
def test_each_paper_table_compares_with_its_reference_row(tmp_path, table):
    rows, ref_label = PRESET_ROWS[table]
    num = 0
    for i, row in enumerate(rows):
        for seed in range(2):
            report = {"table": table, "row": row}
            hydra_job(tmp_path, num, [f"+experiment={table}", f"seed={seed}"], seed,
                      ok(30.0 + i + seed, 10.0 + i), report=report)
            num += 1
    md = write_report(tmp_path, collect(tmp_path))["md"].read_text()
    assert f"reference row **{ref_label}**" in md
    assert f"| {ref_label} | ok | 2 | 0,1 |" in md and "| reference |  | reference |  |" in md
    assert "paper IoU" in md and "Problems" not in md


def test_bad_input_is_reported_and_the_rest_still_written(tmp_path):
    """A partial Table 4 without its reference row, a seed given twice, a job without results."""
    def job(num, row, seed, metrics, extra=()):
        report = {"table": "table4", "row": row}
        if metrics is not None and metrics.get("status") == "ok":
            metrics["report"] = report
        hydra_job(tmp_path, num, ["+experiment=table4", f"adapter={row}", f"seed={seed}", *extra], seed, metrics,
                  report=report)

    job(0, "hgfa", 0, {"status": "failed", "error": "RuntimeError: boom", "task": "train"})
    job(1, "hgfa_no_gatf", 0, ok(30.0, 10.0), ["decoder.dim=32"])
    job(2, "hgfa_no_gatf", 0, ok(31.0, 11.0), ["decoder.dim=64"])  # seed 0 again: the row mixes two settings
    job(3, "hgfa_no_tatr", 0, {"status": "ok", "task": "predict", "report": {"table": "table4"}})
    md = write_report(tmp_path, collect(tmp_path))["md"].read_text()
    assert "| VG3S-base | failed | 0 |" in md and "| w/o GATF | ok | 2 | 0,0 | 30.50 ± 0.71 |" in md
    assert ("w/o GATF: seed 0 occurs in 2 jobs (job 1, job 2; they differ in decoder.dim, which the row key does "
            "not tell apart): not independent seeds") in md
    assert "the reference row VG3S-base (hgfa) has no finished job (failed): no differences computed" in md
    assert "| w/o TATR | no results | 0 |" not in md and "w/o TATR: job 3 (adapter=hgfa_no_tatr seed=0): no results" \
        " (metrics.json has no SC IoU / mIoU (task=predict" in md
    assert "Δ SC IoU" not in md  # nothing to compare with
    assert "| w/o LSFP | missing | 0 |" in md


def test_jobs_of_several_tables(tmp_path):
    hydra_job(tmp_path, 0, ["+experiment=table3"], 0, ok(30.0, 10.0, {"table": "table3", "row": "hgfa"}))
    hydra_job(tmp_path, 1, ["+experiment=table4"], 0, ok(31.0, 10.0, {"table": "table4", "row": "hgfa_no_gatf"}))
    with pytest.raises(SweepError, match=r"mixes jobs of several tables \(table3: job 0; table4: job 1\); report "
                                         r"one with --table NAME"):
        write_report(tmp_path, collect(tmp_path))
    md = write_report(tmp_path, collect(tmp_path), "table3")["md"].read_text()
    assert "job 1 belong to table4, not table3: left out" in md and "| VG3S-base | ok | 1 |" in md


def _report(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vg3s", "report", *args], capture_output=True, text=True,
                          check=False, timeout=120)


def test_report_never_prints_a_traceback_for_a_users_directory(tmp_path):
    single = tmp_path / "run"
    (single / ".hydra").mkdir(parents=True)
    (single / "metrics.json").write_text("{}")
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    mixed = tmp_path / "mixed"
    hydra_job(mixed, 0, [], 0, ok(30.0, 10.0, {"table": "table3", "row": "hgfa"}))
    hydra_job(mixed, 1, [], 0, ok(30.0, 10.0, {"table": "table4", "row": "hgfa"}))
    cases = {tmp_path / "nope": "does not exist", a_file: "is a file, not a sweep directory",
             single: "is the directory of a single run, not a sweep", mixed: "mixes jobs of several tables"}
    for path, message in cases.items():
        out = _report(str(path))
        assert out.returncode == 2 and message in out.stderr, (path, out.stderr)
        assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    damaged = tmp_path / "damaged"
    (damaged / "0" / ".hydra").mkdir(parents=True)
    (damaged / "0" / ".hydra" / "overrides.yaml").write_text(": : [")  # not YAML
    (damaged / "0" / "metrics.json").write_text("[1, 2]")  # not the engine's record
    hydra_job(damaged, 1, ["seed=1"], 1, ok(30.0, 10.0))
    (damaged / "2" / ".hydra").mkdir(parents=True)
    (damaged / "2" / "metrics.json").write_text("{not json")
    out = _report(str(damaged))
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    assert "job 0: failed (metrics.json holds a list" in out.stdout and "job 2: failed (unreadable metrics.json" \
        in out.stdout


def test_report_subcommand_on_an_adhoc_sweep(adhoc):
    out = _report(str(adhoc), "--reference", "adapter=meanpool")
    assert out.returncode == 0, out.stderr
    assert "reference row **adapter=meanpool**" in out.stdout and (adhoc / "table.csv").is_file()


@pytest.mark.parametrize(("effect", "n"), [(0.5, 64), (0.8, 26), (1.0, 17), (2.0, 6)])
def test_seeds_needed_matches_the_published_power_table(effect, n):
    """Cohen's (1988) two-sample table, two-sided 5 %, power 0.8: d = 0.5 -> 64, 0.8 -> 26, 1.0 -> 17 per group
    (and 6 at d = 2, the exact noncentral-t value); the same from the two standard deviations that pool to 1."""
    from vg3s.report.stats import seeds_needed

    assert seeds_needed(effect, 1.0, 1.0) == n
    assert seeds_needed(-effect * 2, math.sqrt(2.0) * 2, 0.0) == n  # sign-free; sd pooled as sqrt((a^2+b^2)/2)
    assert seeds_needed(0.0, 1.0, 1.0) is None and seeds_needed(0.01, 1.0, 1.0, limit=50) is None
    assert seeds_needed(0.3, 0.0, 0.0) == 2
