"""Shared pieces of the persistence tests: the reference vehicle, its model, a hot state."""

from __future__ import annotations

import time

import numpy as np
import pytest

from vtms_ecu.model.cooldown import CoolDown
from vtms_ecu.model.network import Model, State
from vtms_ecu.offline import run_cycle
from vtms_ecu.persistence.fileformat import StoredState
from vtms_ecu.vehicle import Vehicle, load_vehicle

AMBIENT_K = 293.15


@pytest.fixture(scope="session")
def vehicle() -> Vehicle:
    return load_vehicle()


@pytest.fixture(scope="session")
def model(vehicle: Vehicle) -> Model:
    return Model(vehicle.thermal)


@pytest.fixture(scope="session")
def cooldown(model: Model) -> CoolDown:
    return CoolDown(model)


@pytest.fixture(scope="session")
def hot_state(vehicle: Vehicle) -> State:
    """The state at key-off after a WLTC from cold: every node at its own temperature."""
    _, result = run_cycle(vehicle, "wltc", AMBIENT_K, dt_s=0.5)
    state = result.final_state
    assert np.ptp(state.temps_K) > 30.0  # a real spread, or the tests below prove little
    return state


def stored(
    vehicle: Vehicle, state: State, saved_ns: int | None = None, seq: int = 7
) -> StoredState:
    return StoredState(
        state,
        vehicle.id,
        vehicle.digest,
        time.time_ns() if saved_ns is None else saved_ns,
        seq,
        AMBIENT_K,
        {"ambient_last_good_K": AMBIENT_K},
    )
