"""Fixtures of the replay tests (helpers in replay_traffic, a name no other test dir uses)."""

from __future__ import annotations

import pytest
from replay_traffic import drive_table, noise_frames

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.recordings import Frame, table_frames
from vtms_ecu.vehicle import load_vehicle


@pytest.fixture(scope="session")
def db():
    return load_database()


@pytest.fixture(scope="session")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="session")
def traffic(db) -> list[Frame]:
    """30 s of input messages at their cycle times and 200 frames/s of other IDs, sorted."""
    frames = table_frames(drive_table(30.0), db) + noise_frames(30.0, 200.0)
    return sorted(frames, key=lambda f: f.t_ns)
