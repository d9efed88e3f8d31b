"""``benchmarks/bench_gpu.py --dry-run``: the prepared GPU check runs end to end on the CPU (tiny sizes, the ops'
Triton path under the interpreter) and writes its table's JSON."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("triton", reason="triton is not installed (pip install vg3s[gpu]): the dry run needs its "
                                     "interpreter")

pytestmark = pytest.mark.slow

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_gpu.py"
ROWS = {"splatting", "deformable sampling (one block)", "sparse conv (one block)", "FPS", "dropout float32",
        "dropout bfloat16", "VGGT-1B forward (bf16)", "training step", "inference step", "ResNet forward + backward"}


def test_dry_run_writes_every_row(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, str(SCRIPT), "--dry-run", "--out", str(out), "--workdir", str(tmp_path)],
                         capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["dry_run"] and report["tests"]["returncode"] == 0 and "collected" in report["tests"]["summary"]
    rows = {r["name"]: r for r in report["rows"]}
    assert set(rows) == ROWS
    for r in rows.values():
        assert math.isfinite(r["ms"]) and r["ms"] > 0 and r["expected_ms"] is not None and r["expected_ms"] > 0
    assert all(rows[n]["torch_ms"] > 0 for n in ROWS if not n.endswith("step") and not n.startswith("VGGT"))
    assert rows["training step"]["flops"] > rows["inference step"]["flops"] > 0  # backward counted
    assert "| training step" in res.stdout and "CPU (dry run, Triton interpreter)" in res.stdout
