"""Fixtures shared by the VFM tests (helpers live in ``vfm_helpers``)."""

from __future__ import annotations

import pytest
from vfm_helpers import FAMILIES, Family


@pytest.fixture(params=sorted(FAMILIES))
def family(request: pytest.FixtureRequest) -> Family:
    return FAMILIES[request.param]
