"""``python -m vg3s doctor``: the host facts, the precision choice and a demo-time estimate."""

from __future__ import annotations

import re

from vg3s.engine.doctor import main
from vg3s.system.host import host_info
from vg3s.system.precision import resolve_compute_dtype


def test_doctor_reports_host_precision_threads_and_a_demo_estimate(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    h = host_info()
    assert out.startswith(f"host: {h.cpu_name} ({h.machine}; {h.isa_summary})")
    assert f"compute_dtype=auto  {resolve_compute_dtype('auto', 'cpu')} on cpu" in out
    assert re.search(r"compiled CPU kernels\s+(built: \S+\.so|unavailable: .+)", out)
    assert re.search(r"torch threads\s+\d+", out) and "OMP_WAIT_POLICY" in out
    gemm = {m[0]: float(m[1]) for m in re.findall(r"GEMM (float32|bfloat16) 512\^3\s+([\d.]+) GFLOP/s", out)}
    assert set(gemm) == {"float32", "bfloat16"} and all(v > 0 for v in gemm.values())
    step = re.search(r"demo training step\s+([\d.]+) s", out)
    total = re.search(r"expected `make demo`\s+~([\d.]+) min \(data (\d+) s once, (\d+) steps (\d+) s", out)
    assert step and total and float(step.group(1)) > 0
    steps = int(total.group(3))
    assert abs(steps * float(step.group(1)) - int(total.group(4))) <= steps * 0.006  # rounding of the shown step


def test_quick_skips_the_measurements(capsys):
    assert main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "precision" in out and "micro-benchmark" not in out
