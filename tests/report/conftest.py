"""A synthetic-data cache shared by the sweep tests (generated once per session)."""

import pytest


@pytest.fixture(scope="session")
def synthetic_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("synthetic-cache")
