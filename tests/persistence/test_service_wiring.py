"""Persistence in the service core: frames in, the start decision, published status out."""

from __future__ import annotations

import json

import can
import numpy as np
import pandas as pd
import pytest

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.faults import FaultFlag, ServiceMode
from vtms_ecu.model.params import ENGINE_OUTLET
from vtms_ecu.persistence.fileformat import LoadStatus
from vtms_ecu.persistence.warmstart import StartKind
from vtms_ecu.recordings.frames import table_frames
from vtms_ecu.service.core import ServiceCore, drive_frames
from vtms_ecu.service.persist import CorePersistence

NS = 1_000_000_000
WALL0_NS = 1_765_000_000 * NS


@pytest.fixture(scope="module")
def db():
    return load_database(None)


class WallClock:
    """A settable wall clock: the test decides how long the engine was off."""

    def __init__(self, t_ns: int) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns


def _frames(db, seconds, coolant_degC, ambient_degC=20.0, rpm=800.0, bmep_bar=0.5):
    t = np.arange(0.0, seconds + 1.0, 1.0)
    table = pd.DataFrame(
        {
            "time_s": t,
            "engine_speed_rpm": np.full(len(t), rpm),
            "bmep_bar": np.full(len(t), bmep_bar),
            "vehicle_speed_kmh": np.zeros(len(t)),
            "ambient_temp_degC": np.full(len(t), ambient_degC),
            "engine_running": np.full(len(t), 1.0 if rpm > 0 else 0.0),
            "coolant_engine_out_degC": np.full(len(t), coolant_degC),
        }
    )
    return [
        (can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=f.data), f.t_ns)
        for f in table_frames(table, db)
    ]


def _run(db, core, persist, wall, frames):
    """Drive the core; the wall clock follows the tick time. Returns decoded statuses."""
    wall0 = wall.t_ns
    statuses = []
    for t_ns, out in drive_frames(core, frames):
        wall.t_ns = wall0 + t_ns
        persist.after_tick(t_ns)
        for msg in out:
            if msg.arbitration_id == db.get_message_by_name("VirtualTempStatus").frame_id:
                statuses.append(
                    (
                        t_ns / NS,
                        db.decode_message(msg.arbitration_id, msg.data, decode_choices=False),
                    )
                )
    return statuses


def _service(db, vehicle, path, wall, **kw):
    core = ServiceCore(db, vehicle)
    persist = CorePersistence(core, path, wall_ns=wall, background=False, **kw)
    return core, persist


def _mode(status):
    return int(status["ServiceMode"])


def _quals(status):
    return {
        int(status[k])
        for k in ("StagnantCoolantTempQual", "ValveBridgeTempQual", "CoolantTempEngineOutModelQual")
    }


def test_cold_start_is_degraded_until_converged_then_saves(db, vehicle, tmp_path):
    wall = WallClock(WALL0_NS)
    path = tmp_path / "state.json"
    core, persist = _service(db, vehicle, path, wall, save_period_s=10.0)
    assert persist.load().status is LoadStatus.MISSING
    statuses = _run(db, core, persist, wall, _frames(db, 120.0, coolant_degC=60.0))
    assert persist.plan is not None and persist.plan.kind is StartKind.COLD
    assert core.model_state is not None
    # INIT ends with the coolant's second frame. The idling engine's coolant is 40 K above
    # ambient: nothing is known of the head's coolant at first, so it is Degraded (never
    # Valid) until its sigma is within its limit. (The valve bridge's lead over the coolant
    # at idle is small: it is valid at once.)
    in_init = [t for t, s in statuses if _mode(s) == ServiceMode.INIT]
    assert max(in_init, default=0.0) <= 0.2
    valid_from = min(t for t, s in statuses if _quals(s) == {0})
    assert valid_from > 0.5
    early = [s for t, s in statuses if 0.1 < t < 0.5]
    assert early and all(int(s["StagnantCoolantTempQual"]) == 1 for s in early)
    assert all(_quals(s) == {0} for t, s in statuses if t >= valid_from)  # nothing else wrong
    # Saved every 10 s from the first step of the model on, on the fake wall clock.
    doc = json.loads(path.read_bytes())
    assert WALL0_NS + 100 * NS <= doc["saved_wall_time_ns"] <= WALL0_NS + 121 * NS
    persist.close()
    assert json.loads(path.read_bytes())["sequence"] == doc["sequence"] + 1


@pytest.fixture(scope="module")
def after_drive(db, vehicle, tmp_path_factory):
    """The state file after 5 min at 2500 rpm, 8 bar from cold, and its wall time."""
    path = tmp_path_factory.mktemp("drive") / "state.json"
    wall = WallClock(WALL0_NS)
    core, persist = _service(db, vehicle, path, wall)
    persist.load()
    _run(db, core, persist, wall, _frames(db, 300.0, 20.0, rpm=2500.0, bmep_bar=8.0))
    persist.close()
    return path.read_bytes(), wall.t_ns


def _stored_after_drive(after_drive, path):
    data, saved_ns = after_drive
    path.write_bytes(data)
    return saved_ns


def test_warm_restart_after_30_min_continues_from_the_cool_down(db, vehicle, tmp_path, after_drive):
    path = tmp_path / "state.json"
    saved_ns = _stored_after_drive(after_drive, path)
    wall = WallClock(saved_ns + 1800 * NS)
    core, persist = _service(db, vehicle, path, wall)
    assert persist.load().usable
    stored = persist.store.outcome.decoded.stored
    expected = persist.store.cooldown.propagate(stored.state, 1800.0, stored.temp_ambient_K)
    coolant_degC = float(expected.temps_K[ENGINE_OUTLET]) - 273.15 + 1.0  # a sensor error
    statuses = _run(db, core, persist, wall, _frames(db, 20.0, coolant_degC))
    assert persist.plan.kind is StartKind.WARM and not persist.untrusted
    # No hold-back: the status goes from INIT straight to what supervision says.
    last = statuses[-1][1]
    assert _mode(last) == ServiceMode.NORMAL and _quals(last) == {0}
    assert not int(last["FaultFlags"]) & FaultFlag.RESTORED_STATE_UNTRUSTED


def test_block_heater_publishes_untrusted_until_converged(db, vehicle, tmp_path, after_drive):
    path = tmp_path / "state.json"
    saved_ns = _stored_after_drive(after_drive, path)
    wall = WallClock(saved_ns + 12 * 3600 * NS)
    core, persist = _service(db, vehicle, path, wall)
    persist.load()
    statuses = _run(db, core, persist, wall, _frames(db, 120.0, coolant_degC=55.0))
    assert persist.plan.kind is StartKind.REINIT and "block heater" in persist.plan.reason
    flagged = [
        (t, s) for t, s in statuses if int(s["FaultFlags"]) & FaultFlag.RESTORED_STATE_UNTRUSTED
    ]
    assert flagged, "the untrusted restore must be published"
    assert all(_mode(s) >= ServiceMode.DEGRADED and min(_quals(s)) >= 1 for _, s in flagged)
    assert statuses[-1][0] > flagged[-1][0] + 10.0  # cleared once converged ...
    assert _quals(statuses[-1][1]) == {0}  # ... and valid afterwards


def test_bad_file_is_set_aside_and_the_start_is_cold(db, vehicle, tmp_path):
    path = tmp_path / "state.json"
    path.write_bytes(b'{"format": "vtms_ecu.state", "version": 1, "nodes_K": {"oil": 35')
    wall = WallClock(WALL0_NS)
    core, persist = _service(db, vehicle, path, wall)
    outcome = persist.load()
    assert outcome.status is LoadStatus.TRUNCATED and outcome.set_aside_as.exists()
    _run(db, core, persist, wall, _frames(db, 15.0, coolant_degC=20.0))
    assert persist.plan.kind is StartKind.COLD
    assert core.converged.all  # a soaked engine: nothing to converge
    assert path.exists() and json.loads(path.read_bytes())["format"] == "vtms_ecu.state"
