"""Start-up in every order a controller meets: the vehicle first, the service first, a sensor
that comes late, a silent bus, bad first frames; through the service core on a virtual bus
with a fake clock (the vehicle at a warm, steady point: 2000 rpm, 8 bar, coolant 88 degC).

Targets: INIT (qualifier 3) until a plausible coolant temperature is there, never a start
from an assumed one; Degraded within 1 s of the first plausible coolant frame; each output
Valid once its own sigma is within its limit, at most 30 s after that frame at this point;
the mode the supervision counts is the mode published.
"""

from __future__ import annotations

import dataclasses
import json
import logging

import pytest
from cantools.database import Database
from start_rig import WALL0_NS, S, StartRig, first, mode_seconds

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.model.params import ENGINE_OUTLET
from vtms_ecu.persistence.warmstart import StartKind
from vtms_ecu.vehicle import Vehicle, load_vehicle

Q0, Q1, Q3 = Qualifier.VALID, Qualifier.DEGRADED, Qualifier.NOT_AVAILABLE
#: The coolant's first frame is confirmed by its second one, 100 ms later, and published at
#: the next 100 ms tick: Degraded 0.1-0.2 s after the first frame (target 1 s).
DEGRADED_WITHIN_S = 1.0
VALID_WITHIN_S = 30.0
STEADY_NAMES = ("EngineData", "VehicleData", "CoolantData")


@pytest.fixture(scope="module")
def db() -> Database:
    return load_database()


@pytest.fixture(scope="module")
def vehicle() -> Vehicle:
    """The reference vehicle with sigma limits an application of a calibrated model might set.

    What is measured here is the start: how fast the uncertainty a start leaves goes. At this
    point the uncalibrated model's own sigma is ~1.7 K (stagnant), ~35 K (valve bridge) and
    ~2.8 K (coolant model) for good (docs/sigma.md), above the file's limits (2.5, 10, 1.5 K),
    so with those nothing would ever be Valid here (the honest answer, see
    test_with_the_files_own_limits_the_uncalibrated_metal_stays_degraded). The limits below
    are ~25 % above that floor.
    """
    v = load_vehicle()
    limits = {"stagnant_coolant": 2.2, "valve_bridge": 44.0, "coolant_engine_out_model": 3.5}
    u = dataclasses.replace(v.uncertainty, limits_K={**v.uncertainty.limits_K, **limits})
    return dataclasses.replace(v, uncertainty=u)


@pytest.fixture
def rigs():
    made: list[StartRig] = []
    yield made
    for rig in made:
        rig.close()


def _check_start(rig: StartRig, coolant_from_s: float, seconds: float) -> dict[str, float]:
    """Run ``seconds``; assert the start targets; returns the times to Degraded and Valid."""
    published = rig.run(seconds)
    before = [p for p in published if p.t_s < coolant_from_s]
    assert all(p.mode is ServiceMode.INIT and p.qualifiers == (Q3, Q3, Q3) for p in before)
    degraded = first(published, lambda p: p.mode is not ServiceMode.INIT)
    assert degraded is not None
    assert all(q in (Q0, Q1) for q in next(p for p in published if p.t_s == degraded).qualifiers)
    times = {"degraded": degraded - coolant_from_s}
    for i, name in enumerate(("stagnant", "valve_bridge", "coolant_model")):
        valid = first(published, lambda p, i=i: p.qualifiers[i] is Q0)
        assert valid is not None, (name, rig.core.output_sigma)
        times[name] = valid - coolant_from_s
        # Once valid at a steady point, it stays valid.
        assert all(p.qualifiers[i] is Q0 for p in published if p.t_s >= valid), name
    assert times["degraded"] <= DEGRADED_WITHIN_S, times
    assert max(times.values()) <= VALID_WITHIN_S, times
    # The model started from the measured coolant (88 degC), never from a guess.
    assert rig.core.model_state is not None
    # The mode the supervision counted (the daemon's stop line) is the mode published; the
    # last status holds for no time in either count.
    counted = rig.core.diagnostics()["mode_s"]
    published_s = mode_seconds(rig.published)
    for mode, s in counted.items():
        assert published_s.get(mode, 0.0) == pytest.approx(s, abs=1e-9), (mode, counted)
    return times


def test_vehicle_first(db, vehicle, rigs) -> None:
    rig = StartRig(db, vehicle)
    rigs.append(rig)
    times = _check_start(rig, 0.0, 40.0)
    # The slow oil does not hold anything back: the valve bridge is valid while the oil
    # still carries its start uncertainty.
    assert times["valve_bridge"] < 30.0
    assert times["stagnant"] < 2.0  # the pump mixes the head's coolant within a second


@pytest.mark.parametrize("delay_s", [0.5, 2.0, 10.0])
def test_service_first(db, vehicle, rigs, delay_s) -> None:
    rig = StartRig(db, vehicle, send_from_s=dict.fromkeys(STEADY_NAMES, delay_s))
    rigs.append(rig)
    times = _check_start(rig, delay_s, delay_s + 35.0)
    reference = StartRig(db, vehicle)
    rigs.append(reference)
    # However late the vehicle, the start is the same: same times to Degraded and Valid.
    assert times == pytest.approx(_check_start(reference, 0.0, 35.0), abs=0.11)


def test_coolant_sensor_missing_then_appearing(db, vehicle, rigs, caplog) -> None:
    rig = StartRig(db, vehicle, send_from_s={"CoolantData": 20.0})
    rigs.append(rig)
    with caplog.at_level(logging.INFO, logger="vtms_ecu.service.core"):
        times = _check_start(rig, 20.0, 55.0)
    waiting = [r.getMessage() for r in caplog.records if "start waiting" in r.getMessage()]
    assert waiting and "coolant" in waiting[0]
    assert len(waiting) <= 3  # one line per cause, not one per tick
    assert times["degraded"] <= DEGRADED_WITHIN_S


def test_bus_silent_for_a_minute_after_start(db, vehicle, rigs) -> None:
    rig = StartRig(db, vehicle, send_from_s=dict.fromkeys(STEADY_NAMES, 60.0))
    rigs.append(rig)
    silent = rig.run(60.0)
    assert len(silent) == 600  # published every 100 ms all along
    assert all(p.mode is ServiceMode.INIT and p.qualifiers == (Q3, Q3, Q3) for p in silent)
    assert all(p.faults & FaultFlag.COOLANT_DATA_TIMEOUT for p in silent[20:])
    assert rig.core.model_state is None  # nothing assumed, nothing run
    _check_start(rig, 60.0, 35.0)


@pytest.mark.parametrize(
    "first_frames",
    [
        pytest.param({"CoolantTempEngineOut": 180.0}, id="out-of-range"),
        pytest.param({"CoolantTempEngineOut": -45.0}, id="below-range"),
        pytest.param("frozen", id="frozen-sender"),
    ],
)
def test_bad_first_coolant_frames_do_not_seed_the_model(
    db, vehicle, rigs, caplog, first_frames
) -> None:
    rig = StartRig(db, vehicle)
    rigs.append(rig)
    if first_frames == "frozen":
        rig.frozen.add("CoolantData")  # one frame, repeated with its counter, for 3 s
    else:
        rig.values["CoolantData"].update(first_frames)
    with caplog.at_level(logging.INFO, logger="vtms_ecu.service.core"):
        bad = rig.run(3.0)
        assert all(p.mode is ServiceMode.INIT for p in bad)
        assert rig.core.model_state is None
        rig.frozen.clear()
        rig.values["CoolantData"]["CoolantTempEngineOut"] = 88.0
        rig.run(2.0)
    assert rig.core.model_state is not None
    # Seeded by the plausible 88 degC, whatever came first (the observer has moved the
    # outlet by less than the sensor's tolerance since).
    assert float(rig.core.model_state.temps_K[ENGINE_OUTLET]) - 273.15 == pytest.approx(
        88.0, abs=1.0
    )
    waiting = [r.getMessage() for r in caplog.records if "start waiting" in r.getMessage()]
    why = "repeated" if first_frames == "frozen" else "outside"
    assert any(why in line for line in waiting), waiting


def _stored_while_driving(db, vehicle, path) -> None:
    """A first run that drove 5 min at the steady point, then stopped cleanly."""
    rig = StartRig(db, vehicle, state_file=path)
    rig.run(300.0)
    rig.close()


def test_a_late_sensor_rechecks_an_unchecked_start(db, vehicle, rigs, tmp_path, caplog) -> None:
    path = tmp_path / "state.json"
    _stored_while_driving(db, vehicle, path)
    # Restarted 2 min later on the wall clock, the coolant sensor out for 15 s.
    rig = StartRig(
        db,
        vehicle,
        state_file=path,
        wall0_ns=WALL0_NS + 420 * 1_000_000_000,
        send_from_s={"CoolantData": 15.0},
    )
    rigs.append(rig)
    with caplog.at_level(logging.INFO):
        early = rig.run(14.0)
        assert rig.persist.plan.kind is StartKind.UNCHECKED
        started = [p for p in early if p.mode is not ServiceMode.INIT]
        # The stored state starts the model after the 1 s window: untrusted from the first
        # status on (until every output's sigma has come within its limit), never valid
        # while the sensor is out.
        assert started and started[0].t_s <= 1.2
        assert started[0].faults & FaultFlag.RESTORED_STATE_UNTRUSTED
        assert started[0].mode is ServiceMode.DEGRADED
        assert all(Q0 not in p.qualifiers for p in started)
        rig.run(30.0)
    rechecked = [r.getMessage() for r in caplog.records if "re-checked" in r.getMessage()]
    assert len(rechecked) == 1
    assert rig.persist.plan.kind in (StartKind.WARM, StartKind.REINIT)
    last = rig.published[-1]
    assert last.qualifiers == (Q0, Q0, Q0) and not last.faults


def test_a_restart_while_driving_resumes_from_the_file(db, vehicle, rigs, tmp_path) -> None:
    """systemd's Restart=on-failure: killed at 305 s (last save ~5 s before), back 1.5 s later."""
    path = tmp_path / "state.json"
    drive = StartRig(db, vehicle, state_file=path)
    rigs.append(drive)
    drive.run(305.0)  # killed: no clean stop, the file is the last periodic save
    saved = json.loads(path.read_bytes())
    assert saved["version"] == 2 and saved["heat_bias"] != 0.0
    restart_s = 1.5
    rig = StartRig(db, vehicle, state_file=path, wall0_ns=WALL0_NS + round((305.0 + restart_s) * S))
    rigs.append(rig)
    after = rig.run(20.0)
    reference = drive.run(restart_s + 20.0)[round(restart_s * 10) :]
    plan = rig.persist.plan
    assert plan.kind is StartKind.WARM and not plan.untrusted, plan.reason
    # The learned heat bias goes on from where it was saved.
    assert plan.heat_bias == saved["heat_bias"]
    # INIT only until the coolant's second frame: far less than a second.
    resumed = first(after, lambda p: p.mode is not ServiceMode.INIT)
    assert resumed is not None and resumed <= 1.0
    assert not any(p.faults & FaultFlag.RESTORED_STATE_UNTRUSTED for p in after)
    assert after[-1].qualifiers == (Q0, Q0, Q0)
    # The valve bridge is back with the uninterrupted run within a few kelvin: the gap's
    # doubt (the engine may have run on, or stopped) is carried in its sigma meanwhile.
    vb = [abs(a.temps_degC["ValveBridgeTemp"] - b.temps_degC["ValveBridgeTemp"])
          for a, b in zip(after, reference, strict=False)]  # fmt: skip
    assert max(vb[-50:]) < 3.0, vb[::10]


def test_with_the_files_own_limits_the_uncalibrated_metal_stays_degraded(db, rigs) -> None:
    # The packaged file's limits at 2000 rpm, 8 bar: its valve bridge's sigma (~35 K) is above
    # its 10 K limit however long the start is past: Degraded, with the sigma on the bus.
    rig = StartRig(db, load_vehicle())
    rigs.append(rig)
    published = rig.run(60.0)
    late = [p for p in published if p.t_s >= 30.0]
    assert late and all(p.mode is ServiceMode.NORMAL for p in late)
    assert all(p.qualifiers[1] is Q1 for p in late)
    sigma = rig.core.status().sigmas_K.valve_bridge
    assert load_vehicle().uncertainty.limits_K["valve_bridge"] < sigma < 50.0
