from __future__ import annotations

import pytest

from vtms_ecu.vehicle import load_vehicle


@pytest.fixture(scope="session")
def vehicle():
    return load_vehicle()
