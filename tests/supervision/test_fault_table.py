"""Fault injection, one test per row of the fallback table (README), through the service core.

The vehicle side sends E2E-protected frames on a python-can virtual channel on a fake clock;
the fault is injected there (or into the core for model, loop and restore faults). Each row
states its detection time, the FaultFlags bit, ServiceMode and qualifiers published, and the
time to recover after the fault clears; every published frame stays finite and in range.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

import numpy as np
import pytest
from cantools.database import Database
from sv_rig import NOMINAL, Published, Rig, sane

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.service.core import ServiceCore, supervision_params_for
from vtms_ecu.vehicle import Vehicle, load_vehicle

F = FaultFlag
Q0, Q1, Q2 = Qualifier.VALID, Qualifier.DEGRADED, Qualifier.SUBSTITUTE
RPM = 2 * np.pi / 60
TICK_S = 0.1


@pytest.fixture(scope="module")
def db() -> Database:
    return load_database()


@pytest.fixture(scope="module")
def vehicle() -> Vehicle:
    return load_vehicle()


@pytest.fixture(scope="module")
def warm(vehicle: Vehicle) -> State:
    """The model after 20 min at the nominal operating point: what the vehicle side sends."""
    e = NOMINAL["EngineData"]
    v = NOMINAL["VehicleData"]
    u = Inputs(e["EngineSpeed"] * RPM, e["BMEP"] * 1e5, v["VehicleSpeed"] / 3.6, 288.15, True)
    model = Model(vehicle.thermal)
    state = State.uniform(288.15)
    for _ in range(1200):
        state, _ = model.step(state, u, 1.0)
    return state


def make_rig(db: Database, vehicle: Vehicle, warm: State | None, **params: object) -> Rig:
    sup = dataclasses.replace(supervision_params_for(vehicle), **params)
    core = ServiceCore(db, vehicle, supervision=sup)
    rig = Rig(db, core)
    if warm is not None:
        core.restore(warm)
        core.report_restored(True)
        # The sensor reads what the warm model says, to its 0.1 K resolution.
        rig.values["CoolantData"]["CoolantTempEngineOut"] = round(
            float(warm.temps_K[7]) - 273.15, 1
        )
    return rig


@dataclass(frozen=True)
class Row:
    """One row of the fallback table."""

    bit: FaultFlag
    inject: Callable[[Rig], None]
    clear: Callable[[Rig], None]
    detect_s: float  # stated detection time (from the injection; one tick included)
    mode: ServiceMode
    qualifiers: tuple[Qualifier, Qualifier, Qualifier]
    recover_s: float  # stated time from the fault clearing to NORMAL, qualifiers as the sigma
    hold_s: float = 4.0  # how long the fault is kept injected


def _set(message: str, signal: str, value: float) -> Callable[[Rig], None]:
    def apply(rig: Rig) -> None:
        rig.values[message][signal] = value

    return apply


def _nominal(message: str, signal: str) -> Callable[[Rig], None]:
    def apply(rig: Rig) -> None:
        rig.values[message][signal] = NOMINAL[message][signal]

    return apply


def _shift_sensor(delta: float) -> Callable[[Rig], None]:
    def apply(rig: Rig) -> None:
        rig.values["CoolantData"]["CoolantTempEngineOut"] += delta

    return apply


def _overrun(rig: Rig) -> None:
    rig.overrun_next_tick = True


def _model_off_by(delta_K: float) -> Callable[[Rig], None]:
    def apply(rig: Rig) -> None:
        state = rig.core.model_state
        assert state is not None
        rig.core.restore(State.from_temps(state.temps_K + delta_K, state.pellet_K, state.opening))

    return apply


def _model_insane(rig: Rig) -> None:
    rig.core.restore(State.uniform(5000.0))


def _nothing(rig: Rig) -> None:
    return None


ENGINE_RECOVERY_S = 2.0 + 20.0 + 0.5  # recovery_s, then DEGRADED for fallback_recovery_s
FALLBACK_Q = (Q2, Q2, Q2)
DEGRADED_Q = (Q1, Q1, Q1)
SENSOR_Q = (Q1, Q1, Q2)  # the model's engine-out coolant is the sensor's substitute

ROWS: dict[str, Row] = {
    "engine_data_timeout": Row(
        F.ENGINE_DATA_TIMEOUT,
        lambda r: r.mute.add("EngineData"),
        lambda r: r.mute.discard("EngineData"),
        0.3,
        ServiceMode.FALLBACK,
        FALLBACK_Q,
        ENGINE_RECOVERY_S,
    ),
    "engine_data_e2e": Row(
        F.ENGINE_DATA_E2E,
        lambda r: r.corrupt.add("EngineData"),
        lambda r: r.corrupt.discard("EngineData"),
        0.2,
        ServiceMode.FALLBACK,
        FALLBACK_Q,
        ENGINE_RECOVERY_S + 0.1,  # five good frames to decay the E2E debounce
    ),
    "engine_speed_invalid": Row(
        F.ENGINE_SPEED_IMPLAUSIBLE,
        _set("EngineData", "EngineSpeed", 12000.0),
        _nominal("EngineData", "EngineSpeed"),
        0.15,
        ServiceMode.FALLBACK,
        FALLBACK_Q,
        ENGINE_RECOVERY_S,
    ),
    "bmep_invalid": Row(
        F.BMEP_IMPLAUSIBLE,
        _set("EngineData", "BMEP", 38.0),
        _nominal("EngineData", "BMEP"),
        0.15,
        ServiceMode.FALLBACK,
        FALLBACK_Q,
        ENGINE_RECOVERY_S,
    ),
    "speed_without_engine_running": Row(
        F.INPUT_COMBINATION_IMPLAUSIBLE,
        _set("EngineData", "EngineRunning", 0),
        _nominal("EngineData", "EngineRunning"),
        1.15,
        ServiceMode.FALLBACK,
        FALLBACK_Q,
        1.0 + ENGINE_RECOVERY_S,
    ),
    "vehicle_data_timeout": Row(
        F.VEHICLE_DATA_TIMEOUT,
        lambda r: r.mute.add("VehicleData"),
        lambda r: r.mute.discard("VehicleData"),
        1.2,
        ServiceMode.DEGRADED,
        DEGRADED_Q,
        2.5,
    ),
    "ambient_invalid": Row(
        F.AMBIENT_TEMP_IMPLAUSIBLE,
        _set("VehicleData", "AmbientTemp", 80.0),
        _nominal("VehicleData", "AmbientTemp"),
        0.2,
        ServiceMode.DEGRADED,
        DEGRADED_Q,
        2.5,
    ),
    "coolant_sensor_jump": Row(
        F.COOLANT_SENSOR_FAULT,
        _shift_sensor(9.0),
        _shift_sensor(-9.0),
        0.2,
        ServiceMode.DEGRADED,
        SENSOR_Q,
        11.0 + 2.5,  # the jump back is a jump too: 1 s window + 10 s hold, then recovery_s
    ),
    "coolant_data_timeout": Row(
        F.COOLANT_DATA_TIMEOUT,
        lambda r: r.mute.add("CoolantData"),
        lambda r: r.mute.discard("CoolantData"),
        1.2,
        ServiceMode.DEGRADED,
        SENSOR_Q,
        2.5,
    ),
    "model_divergence": Row(
        F.MODEL_DIVERGENCE,
        _model_off_by(30.0),
        _nothing,
        5.3,
        ServiceMode.DEGRADED,
        SENSOR_Q,
        30.0 + 2.5,  # held 30 s after the re-initialisation
        hold_s=5.5,
    ),
    "model_state_invalid": Row(
        F.MODEL_STATE_INVALID,
        _model_insane,
        _nothing,
        0.1,
        ServiceMode.FALLBACK,
        FALLBACK_Q,
        10.0 + 20.5,  # held 10 s, then DEGRADED for fallback_recovery_s
        hold_s=0.1,
    ),
    "loop_overrun": Row(
        F.LOOP_OVERRUN,
        _overrun,
        _nothing,
        0.1,
        ServiceMode.DEGRADED,
        DEGRADED_Q,
        5.0 + 2.5,
        hold_s=0.1,
    ),
}


@pytest.fixture
def rig_factory(db: Database, vehicle: Vehicle, warm: State) -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def factory(warm_start: bool = True, **params: object) -> Rig:
        rigs.append(make_rig(db, vehicle, warm if warm_start else None, **params))
        return rigs[-1]

    yield factory
    for rig in rigs:
        rig.close()


def check_row(rig: Rig, row: Row) -> None:
    before = rig.run(3.0)
    assert rig.last.mode is ServiceMode.NORMAL and rig.last.faults == F(0), rig.last
    valve_before = rig.last.temps_degC["ValveBridgeTemp"]
    row.inject(rig)
    during = rig.run(row.hold_s)
    hit = [p for p in during if p.faults & row.bit]
    assert hit, f"{row.bit!r} never raised"
    detected_s = (hit[0].t_ns - before[-1].t_ns) / 1e9
    assert detected_s <= row.detect_s + 1e-9
    late = [p for p in during if p.t_ns >= hit[0].t_ns]
    assert all(p.mode is row.mode for p in late), [p.mode for p in late]
    assert all(p.qualifiers == row.qualifiers for p in late), {p.qualifiers for p in late}
    if row.qualifiers == SENSOR_Q and row.bit != F.MODEL_DIVERGENCE:
        # The substitute of a failed sensor: the model's estimate, continuing where it was.
        coolant_before = before[-1].temps_degC["CoolantTempEngineOutModel"]
        assert all(
            abs(p.temps_degC["CoolantTempEngineOutModel"] - coolant_before) < 1.0 for p in late
        )
    if row.mode is ServiceMode.FALLBACK:
        # In fallback the valve bridge errs hot: never below the fault-free steady value.
        assert min(p.temps_degC["ValveBridgeTemp"] for p in late) >= valve_before - 0.5
    row.clear(rig)
    after = rig.run(row.recover_s + 3.0)
    # Recovered: NORMAL, and each output Valid where its sigma is within its limit, Degraded
    # where it is not (at this warm part load the uncalibrated model's valve bridge and its
    # coolant-side outputs are not within theirs: docs/sigma.md).
    limits = rig.core.vehicle.uncertainty.limits_K
    recovered = [
        p
        for p in after
        if p.faults == F(0)
        and p.mode is ServiceMode.NORMAL
        and p.qualifiers == allowed_by_sigma(p, limits)
    ]
    assert recovered, (after[-1].faults, after[-1].mode)
    recovered_s = (recovered[0].t_ns - during[-1].t_ns) / 1e9
    assert recovered_s <= row.recover_s + TICK_S
    first = after.index(recovered[0])
    # Hysteresis: once recovered it stays recovered.
    assert all(p.mode is ServiceMode.NORMAL for p in after[first:])
    assert all(sane(p) for p in [*before, *during, *after])


def allowed_by_sigma(p: Published, limits: Mapping[str, float]) -> tuple[Qualifier, ...]:
    names = ("stagnant_coolant", "valve_bridge", "coolant_engine_out_model")
    return tuple(Q0 if s <= limits[n] else Q1 for s, n in zip(p.sigmas_K, names, strict=False))


@pytest.mark.parametrize("name", list(ROWS))
def test_fault_table_row(rig_factory: Callable[..., Rig], name: str) -> None:
    check_row(rig_factory(), ROWS[name])


def test_missing_vehicle_data_no_ram_air_and_ambient_held_then_conservative(
    rig_factory: Callable[..., Rig],
) -> None:
    rig = rig_factory(ambient_hold_s=3.0)
    rig.run(3.0)
    rig.mute.add("VehicleData")
    rig.run(1.5)
    inputs = rig.core.status().inputs
    assert inputs["vehicle_speed_m_s"] == 0.0  # no ram air: the conservative side
    assert inputs["temp_ambient_K"] == pytest.approx(288.15, abs=0.05)  # the last good value
    rig.run(2.0)
    assert rig.core.status().inputs["temp_ambient_K"] == pytest.approx(313.15)  # 40 degC
    assert rig.last.mode is ServiceMode.DEGRADED
    assert all(sane(p) for p in rig.published)


def test_failed_sensor_substitute_is_the_model_estimate(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory()
    rig.run(3.0)
    before = rig.last.temps_degC["CoolantTempEngineOutModel"]
    rig.mute.add("CoolantData")
    during = rig.run(30.0)
    late = during[15:]
    assert all(p.qualifiers[2] is Q2 for p in late)
    # Open loop at a steady operating point: the substitute stays where the model was.
    assert all(abs(p.temps_degC["CoolantTempEngineOutModel"] - before) < 1.0 for p in late)


def test_untrusted_restored_state_degrades_until_it_settled(
    rig_factory: Callable[..., Rig],
) -> None:
    rig = rig_factory()
    rig.core.report_restored(False)  # the persistence rejected what it found
    published = rig.run(63.0)
    running = [p for p in published if p.mode is not ServiceMode.INIT]
    assert running[0].faults & F.RESTORED_STATE_UNTRUSTED
    assert running[0].qualifiers == DEGRADED_Q
    assert running[0].t_ns <= 0.2e9
    flagged = [p for p in running if p.faults & F.RESTORED_STATE_UNTRUSTED]
    assert 59.5 <= (flagged[-1].t_ns - flagged[0].t_ns) / 1e9 <= 60.0
    assert rig.last.mode is ServiceMode.NORMAL
    assert all(sane(p) for p in published)


@pytest.mark.slow
def test_frozen_coolant_sensor_is_detected(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(warm_start=False)
    rig.values["CoolantData"]["CoolantTempEngineOut"] = 15.0  # stuck at the cold-start value
    rig.values["EngineData"]["BMEP"] = 12.0  # working hard: the model must warm up
    published = rig.run(150.0)
    frozen = [p for p in published if p.faults & F.COOLANT_SENSOR_FAULT]
    assert frozen, "a stuck sensor on a warming engine was not flagged"
    assert frozen[0].t_ns <= 130e9  # the 120 s window, once the model moved 10 K
    assert frozen[-1].qualifiers == SENSOR_Q
    assert frozen[-1].t_ns == published[-1].t_ns  # it stays flagged while stuck
    assert all(sane(p) for p in published)
