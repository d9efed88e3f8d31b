"""Adapter tests run torch on one thread.

Their tensors are tiny, and on a busy 2-core machine (CI, parallel jobs) two OpenMP threads spend
most of a step waiting for each other: the DPT conformance check took 8 s with 2 threads and
0.1 s with 1 under load.
"""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
