"""Fixtures of the supervision tests."""

from __future__ import annotations

import pytest
from sv_harness import Harness, make_supervisor


@pytest.fixture
def harness() -> Harness:
    return Harness(make_supervisor())
