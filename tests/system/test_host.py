"""vg3s.system.host: the host line names the CPU's family and model, which tell two "AMD EPYC" hosts apart."""

from __future__ import annotations

from vg3s.system import host


def test_the_host_line_names_family_and_model(monkeypatch):
    cpuinfo = {"model name": "AMD EPYC", "cpu family": "26", "model": "2", "flags": "avx2 fma avx512f avx512_bf16"}
    monkeypatch.setattr(host, "_cpuinfo", lambda: cpuinfo)
    host.host_info.cache_clear()
    try:
        assert host.host_info().cpu_id == "family 26, model 2"
        assert host.host_line().startswith("host: AMD EPYC family 26, model 2 (")
        monkeypatch.setattr(host, "_cpuinfo", lambda: {"model name": "Some Arm CPU"})
        host.host_info.cache_clear()
        assert host.host_info().cpu_id == "" and host.host_line().startswith("host: Some Arm CPU (")
    finally:
        host.host_info.cache_clear()
