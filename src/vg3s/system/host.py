"""The host: CPU model, the ISA features vg3s's speed depends on, usable cores and memory.

Read from ``/proc/cpuinfo`` on Linux (x86 ``flags``, Arm ``Features``), ``platform`` elsewhere; the usable
cores are the process's CPU affinity capped by a cgroup CPU quota (a container limited to 2 CPUs on a
64-core server must not start 64 threads). Nothing here imports torch.
"""

from __future__ import annotations

import functools
import math
import os
import platform
from dataclasses import dataclass
from pathlib import Path

__all__ = ["HostInfo", "host_info", "host_line", "usable_cpus", "cache_root"]

#: ISA features reported by :func:`host_info` (x86 ``flags`` / Arm ``Features`` names), in display order
FEATURES = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "asimd", "sve", "bf16")


@dataclass(frozen=True)
class HostInfo:
    """Facts about the machine (all read without timing anything).

    Attributes:
        cpu_model: e.g. ``"AMD EPYC"`` or ``"Intel(R) Xeon(R) Platinum 8481C"``.
        machine: ``platform.machine()`` (``x86_64``, ``aarch64``, ...).
        features: the subset of :data:`FEATURES` the CPU reports.
        logical_cpus: ``os.cpu_count()``.
        usable_cpus: CPUs this process may use (affinity, capped by a cgroup quota).
        memory_gib: total memory, ``nan`` when unknown.
        cpu_id: the x86 family / model numbers (``"family 26, model 2"``): two hosts that both call themselves
            "AMD EPYC" may be a Zen 3 and a Zen 5; empty where ``/proc/cpuinfo`` has none.
    """

    cpu_model: str
    machine: str
    features: tuple[str, ...]
    logical_cpus: int
    usable_cpus: int
    memory_gib: float
    cpu_id: str = ""

    @property
    def cpu_name(self) -> str:
        """The model with its family / model numbers where known: ``"AMD EPYC family 25, model 1"``."""
        return f"{self.cpu_model} {self.cpu_id}" if self.cpu_id else self.cpu_model

    @property
    def native_bf16_isa(self) -> bool:
        """The CPU has bf16 matrix instructions (AVX512-BF16, AMX-BF16, or Arm's BF16 extension)."""
        return any(f in self.features for f in ("avx512_bf16", "amx_bf16", "bf16"))

    @property
    def isa_summary(self) -> str:
        """``"AVX2+FMA, no AVX-512, no AMX"``-style summary of the vector ISA."""
        f = set(self.features)
        if self.machine.lower() in ("x86_64", "amd64", "i686", "x86"):
            parts = ["AVX2+FMA" if {"avx2", "fma"} <= f else ("AVX2" if "avx2" in f else "no AVX2")]
            parts.append("AVX-512" + (" +BF16" if "avx512_bf16" in f else "") if "avx512f" in f else "no AVX-512")
            parts.append("AMX-BF16" if "amx_bf16" in f else "no AMX")
            return ", ".join(parts)
        parts = [n for n, k in (("NEON", "asimd"), ("SVE", "sve"), ("BF16", "bf16")) if k in f]
        return ", ".join(parts) or "no SIMD features reported"


def _cpuinfo() -> dict[str, str]:
    """The first processor's ``key: value`` lines of ``/proc/cpuinfo`` (empty off Linux)."""
    out: dict[str, str] = {}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return out
    for line in text.splitlines():
        if not line.strip():
            if out:
                break
            continue
        key, _, value = line.partition(":")
        out.setdefault(key.strip(), value.strip())
    return out


def _cgroup_cpu_limit() -> float | None:
    """CPUs allowed by a cgroup v2 (``cpu.max``) or v1 (``cfs_quota_us``) quota, ``None`` when unlimited."""
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").read_text())
        period = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us").read_text())
        return None if quota <= 0 else quota / period
    except (OSError, ValueError):
        return None


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity mask, capped by a cgroup CPU quota (at least 1)."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    limit = _cgroup_cpu_limit()
    if limit is not None:
        n = min(n, max(1, math.floor(limit)))
    return max(1, n)


def _memory_gib() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / 2**20
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (AttributeError, ValueError, OSError):
        return math.nan


@functools.lru_cache(maxsize=1)
def host_info() -> HostInfo:
    """The :class:`HostInfo` of this machine (read once per process)."""
    info = _cpuinfo()
    model = info.get("model name") or info.get("Model") or info.get("Hardware") or platform.processor() or "unknown CPU"
    words = set((info.get("flags") or info.get("Features") or "").split())
    family, number = info.get("cpu family"), info.get("model")
    cpu_id = f"family {family}, model {number}" if family and number else ""
    return HostInfo(cpu_model=" ".join(model.split()), machine=platform.machine(),
                    features=tuple(f for f in FEATURES if f in words), logical_cpus=os.cpu_count() or 1,
                    usable_cpus=usable_cpus(), memory_gib=_memory_gib(), cpu_id=cpu_id)


def host_line() -> str:
    """One line naming the host, printed first by every benchmark: CPU, ISA, cores, memory, torch."""
    h = host_info()
    try:
        from importlib.metadata import version

        torch_version = version("torch")
    except Exception:  # noqa: BLE001 - torch missing or unregistered: the line still names the CPU
        torch_version = "not installed"
    return (f"host: {h.cpu_name} ({h.machine}; {h.isa_summary}), {h.usable_cpus} of {h.logical_cpus} CPUs usable, "
            f"{h.memory_gib:.0f} GiB, torch {torch_version}")


def cache_root() -> Path:
    """vg3s's cache directory: ``$VG3S_CACHE_DIR`` or ``~/.cache/vg3s`` (compiled kernels, host probes)."""
    return Path(os.environ.get("VG3S_CACHE_DIR", Path.home() / ".cache" / "vg3s")).expanduser()
