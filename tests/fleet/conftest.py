"""Fleet fixtures: a few short generated recordings and an in-process cluster on 127.0.0.1."""

from __future__ import annotations

from pathlib import Path

import pytest

from vtms_ecu.fleet.generate import write_fleet
from vtms_ecu.vehicle import load_vehicle

pytest.importorskip("distributed")


@pytest.fixture(scope="session")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="session")
def recordings(tmp_path_factory: pytest.TempPathFactory, vehicle) -> list[Path]:
    """Four 10-minute drives, generated once per session (read-only for the tests)."""
    folder = tmp_path_factory.mktemp("fleet-recordings")
    return write_fleet(folder, vehicle, count=4, duration_s=600.0, seed=7)


@pytest.fixture(scope="module")
def client():
    """Two worker threads in this process: fast to start, the same scheduler and protocol.

    One per module, closed after it: an idle cluster draws from the global ``random`` (10
    times in 5 s), which later tests' hypothesis strategies see as their own use of it."""
    from vtms_ecu.fleet.runner import fleet_client

    with fleet_client(n_workers=2, processes=False) as c:
        yield c
