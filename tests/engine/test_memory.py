"""retain_freed_memory: after it, freeing and re-allocating a large block costs no new page faults."""

from __future__ import annotations

import subprocess
import sys

import pytest

# Allocate and free a 64 MiB tensor 10 times after 10 warm-up rounds, counting minor page faults: with
# glibc's default policy every allocation is a fresh mmap (16,384 faults each); with freed memory retained
# the heap's blocks are reused. Run in a subprocess so the test process keeps glibc's defaults.
_PROBE = """
import resource, sys, torch
from vg3s.engine.memory import retain_freed_memory
if sys.argv[1] == "retain":
    assert retain_freed_memory() and retain_freed_memory()  # idempotent
for _ in range(10):  # the heap settles: a request a little larger than a freed block may extend it
    torch.ones(16 * 2**20)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    torch.ones(16 * 2**20)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc policy")
def test_retained_memory_is_reused_without_page_faults() -> None:
    default, retained = _faults("default"), _faults("retain")
    assert default > 10 * 10_000  # every 64 MiB allocation re-faulted (16,384 pages)
    assert retained < 1_000
