"""The test harness itself (tests/conftest.py): torch threads in one process and under pytest-xdist workers."""

from __future__ import annotations

import os

import pytest
import torch

from vg3s.system.host import usable_cpus

_MARK = "VG3S_TESTS_DEFAULT_THREADS"  # tests/conftest.py: set beside a default it chose


def test_each_process_gets_its_share_of_the_cores():
    if os.environ.get(_MARK) != os.environ.get("OMP_NUM_THREADS"):
        pytest.skip("OMP_NUM_THREADS was set by the caller: the harness keeps it")
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    expected = max(1, usable_cpus() // workers) if workers else 2
    assert os.environ["OMP_NUM_THREADS"] == str(expected) and torch.get_num_threads() == expected
