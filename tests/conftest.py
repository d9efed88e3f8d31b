"""Shared pytest fixtures."""

import os

import pytest

from vg3s.system.host import usable_cpus

# Tests must not depend on how many threads the machine has; 2 matches CI. Under pytest-xdist (`make test` runs one
# worker per usable core, at most MAX_WORKERS) the workers share the cores instead: a worker inherits the
# controller's environment, so the marker tells a default (replaced) from a user's OMP_NUM_THREADS (kept).
MAX_WORKERS = 4
_MARK = "VG3S_TESTS_DEFAULT_THREADS"
if "OMP_NUM_THREADS" not in os.environ or os.environ.get(_MARK) == os.environ["OMP_NUM_THREADS"]:
    _workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    os.environ["OMP_NUM_THREADS"] = os.environ[_MARK] = str(max(1, usable_cpus() // _workers) if _workers else 2)

import torch  # noqa: E402  (after OMP_NUM_THREADS)

# Without a GPU the Triton kernel tests (tests/ops) run under Triton's interpreter. Triton reads
# TRITON_INTERPRET when it is first imported, and importing torch._dynamo (any test module that uses
# torch.compile) imports it: so it is set here, before any test module is collected.
if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")


@pytest.hookimpl(optionalhook=True)  # a pytest-xdist hook: plain pytest runs without it
def pytest_xdist_auto_num_workers(config) -> int:
    """``-n auto``: the usable cores (affinity and cgroup quota, not the host's count), at most MAX_WORKERS."""
    return min(usable_cpus(), MAX_WORKERS)
