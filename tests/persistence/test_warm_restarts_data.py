"""The Toyota recordings' warm restarts: a start from the measured coolant raises no fault.

The carOBD set (../shared/data/carobd) has three trips that start with a warm engine (41, 51
and 70 degC). The service has no state file from the trip before, so it starts cold from the
first measured coolant temperature (the soak profile) and must neither flag anything nor
publish a model far from the sensor because of that start.
"""

from __future__ import annotations

import can
import numpy as np
import pytest

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.faults import FaultFlag, ServiceMode
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.params import ENGINE_OUTLET
from vtms_ecu.persistence.warmstart import StartKind
from vtms_ecu.recordings import read_recording
from vtms_ecu.recordings.frames import table_frames
from vtms_ecu.service.core import ServiceCore, drive_frames
from vtms_ecu.service.persist import CorePersistence

AMBIENT_DEGC = 27.0  # the set has no ambient sensor; its README: Brazil, ~25-30 degC
WINDOW_S = 120.0  # the start decides the first minutes; the rest of a trip is the model's
WALL_NS = 1_765_000_000 * 1_000_000_000


def _warm_restarts(data_dir, vehicle):
    found = {}
    for path in sorted((data_dir / "carobd").glob("*.csv")):
        table = read_recording(path, preset="carobd", vehicle=vehicle, ambient_degC=AMBIENT_DEGC)
        if 40.0 <= float(table["coolant_engine_out_degC"].iloc[0]) <= 80.0:
            found[path.stem] = table[table["time_s"] <= WINDOW_S].reset_index(drop=True)
    return found


@pytest.fixture(scope="module")
def warm_restarts(shared_data, vehicle):
    found = _warm_restarts(shared_data, vehicle)
    assert len(found) >= 3, sorted(found)  # drive3, live4, drive8 per the data README
    return found


def _replay(db, vehicle, table, tmp_path):
    core = ServiceCore(db, vehicle)
    persist = CorePersistence(
        core, tmp_path / "state.json", wall_ns=lambda: WALL_NS, background=False
    )
    persist.load()
    frames = [
        (can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=f.data), f.t_ns)
        for f in table_frames(table, db)
    ]
    t_meas = table["time_s"].to_numpy(float)
    coolant = table["coolant_engine_out_degC"].to_numpy(float) + 273.15
    faults, gaps, modes = FaultFlag(0), [], []
    for t_ns, _out in drive_frames(core, frames):
        status = core.status()
        faults |= status.faults
        modes.append((t_ns / 1e9, status.mode))
        if core.model_state is not None:
            model_out = float(core.model_state.temps_K[ENGINE_OUTLET])
            gaps.append((t_ns / 1e9, model_out - float(np.interp(t_ns / 1e9, t_meas, coolant))))
    return persist, faults, np.array(gaps), modes


def _gap_from_ambient(vehicle, table, seconds):
    """The same window from a soaked engine at ambient: what a start without a sensor gives."""
    model = Model(vehicle.thermal)
    state = State.uniform(AMBIENT_DEGC + 273.15)
    t = table["time_s"].to_numpy(float)
    for k in range(int(np.searchsorted(t, seconds))):
        row = table.iloc[k]
        inputs = Inputs(
            float(row["engine_speed_rpm"]) * np.pi / 30,
            float(row["bmep_bar"]) * 1e5,
            float(row["vehicle_speed_kmh"]) / 3.6,
            AMBIENT_DEGC + 273.15,
            bool(row["engine_running"]),
        )
        state, _ = model.step(state, inputs, float(t[k + 1] - t[k]))
    measured = float(np.interp(t[k + 1], t, table["coolant_engine_out_degC"])) + 273.15
    return float(state.temps_K[ENGINE_OUTLET]) - measured


@pytest.mark.slow
@pytest.mark.data
def test_warm_restarts_start_from_the_sensor_without_a_fault(warm_restarts, vehicle, tmp_path):
    db = load_database(None)
    for name, table in warm_restarts.items():
        persist, faults, gaps, modes = _replay(db, vehicle, table, tmp_path / name)
        first_degC = float(table["coolant_engine_out_degC"].iloc[0])
        assert persist.plan is not None and persist.plan.kind is StartKind.COLD, name
        assert persist.plan.state.temps_K[ENGINE_OUTLET] == pytest.approx(first_degC + 273.15)
        # No fault of any kind: no restored-state, model-state, divergence or sensor fault.
        assert faults == FaultFlag(0), (name, faults)
        # Every output converges within the window (the pump runs from the start).
        assert persist.core.converged.all, (name, persist.core.output_sigma)
        assert modes[-1][1] is ServiceMode.NORMAL, name
        # The first minute, where the initial state dominates: the model stays within the
        # OBD-style rationality band (10 K) of the sensor ...
        early = gaps[gaps[:, 0] <= 60.0, 1]
        assert np.max(np.abs(early)) < 10.0, (name, np.round(early[::10], 1))
        # ... far closer than a start from ambient would be at the same moment.
        assert abs(early[-1]) < 0.5 * abs(_gap_from_ambient(vehicle, table, 60.0)), name
