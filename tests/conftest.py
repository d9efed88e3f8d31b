"""Shared pytest fixtures."""

import os

# Tests must not depend on how many threads the machine has; 2 matches CI.
os.environ.setdefault("OMP_NUM_THREADS", "2")
