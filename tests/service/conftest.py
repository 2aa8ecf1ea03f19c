"""Fixtures of the service tests: the DBC, the reference vehicle, input frames, a core."""

from __future__ import annotations

from pathlib import Path

import pytest
from cantools.database import Database
from service_frames import InputFrames

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.vehicle import Vehicle, load_vehicle

_REPO_DBC = Path(__file__).resolve().parents[2] / "dbc" / "vtms_ecu.dbc"


@pytest.fixture(scope="session")
def db() -> Database:
    return load_database(_REPO_DBC)


@pytest.fixture(scope="session")
def vehicle() -> Vehicle:
    return load_vehicle()


@pytest.fixture
def inputs(db: Database) -> InputFrames:
    return InputFrames(db)


@pytest.fixture
def core(db: Database, vehicle: Vehicle) -> ServiceCore:
    return ServiceCore(db, vehicle)
