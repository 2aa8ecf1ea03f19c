"""SAE J1939 through the packaged map: PGN matching, source addresses, "not available"."""

from __future__ import annotations

import math

import can
import pytest

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.canio.mapped import j1939_missing_from, j1939_pgn
from vtms_ecu.inputmap import load_input_map
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.service.j1939_sim import J1939Engine
from vtms_ecu.vehicle import load_vehicle

S = 1_000_000_000
MS = 1_000_000


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


def make_core(vehicle) -> ServiceCore:
    inputs = load_input_map("j1939", vehicle_max_torque_Nm=vehicle.engine.max_torque_Nm)
    return ServiceCore(load_database(), vehicle, inputs=inputs)


def test_not_available_ranges_follow_j1939_71():
    assert j1939_missing_from(8) == 0xFB  # 0..250 valid
    assert j1939_missing_from(16) == 0xFB00  # 0..64255 valid
    assert j1939_missing_from(2) == 2  # 10 error, 11 not available
    assert j1939_missing_from(4) == 14
    assert j1939_pgn(0x0CF00400) == 61444  # EEC1, any priority
    assert j1939_pgn(0x18F00400) == 61444
    assert j1939_pgn(0x18EA00F9) == 0xEA00  # PDU1: the destination address is no part of it


def run(core: ServiceCore, engine: J1939Engine, seconds: float, bus_pair=None) -> None:
    """The simulator's frames through python-can's virtual bus into the core, ticks at 100 ms."""
    with (
        can.Bus(interface="virtual", channel="vtms-j1939") as tx,
        can.Bus(interface="virtual", channel="vtms-j1939") as rx,
    ):
        t_end = engine.t_ns + round(seconds * S)
        next_tick = engine.t_ns
        while engine.t_ns < t_end:
            for frame in engine.step(10 * MS):
                tx.send(frame)
                got = rx.recv(1.0)
                core.on_frame(got, engine.t_ns)
            if engine.t_ns >= next_tick:
                core.tick(next_tick)
                next_tick += 100 * MS


def test_j1939_engine_runs_the_service(vehicle):
    core = make_core(vehicle)
    engine = J1939Engine(rpm=1400.0, torque_pct=40.0, coolant_degC=85.0)
    run(core, engine, 12.0)
    status = core.status()
    assert status.mode.name == "NORMAL", status.faults
    assert status.inputs["engine_speed_rad_s"] == pytest.approx(1400.0 * math.pi / 30)
    # SPN 513 is relative to the reference torque (here the vehicle file's max_torque_Nm).
    torque = 0.40 * vehicle.engine.max_torque_Nm
    expected_bmep = 4 * math.pi * torque / vehicle.engine.displacement_m3
    assert status.inputs["bmep_Pa"] == pytest.approx(expected_bmep, rel=1e-9)
    assert status.inputs["temp_ambient_K"] == pytest.approx(273.15 + 21.0, abs=0.04)
    assert status.inputs["fan_duty"] == pytest.approx(0.2)
    assert status.counters["rx.EEC1.ok"] > 100


def test_not_available_is_a_flagged_missing_input_never_a_value(vehicle):
    core = make_core(vehicle)
    engine = J1939Engine(rpm=1400.0, torque_pct=40.0, coolant_degC=85.0)
    run(core, engine, 12.0)
    before = core.latest_inputs["temp_coolant_engine_out_K"]
    engine.coolant_raw = 0xFF  # the sensor is "not available"
    engine.speed_raw = 0xFE10  # engine speed: "error"
    run(core, engine, 3.0)
    status = core.status()
    assert status.faults & FaultFlag.COOLANT_SENSOR_FAULT
    assert status.faults & FaultFlag.ENGINE_SPEED_IMPLAUSIBLE
    assert status.mode.name == "FALLBACK"  # no engine speed: the engine substitute
    assert "engine_speed_rad_s" in status.substituted
    assert status.counters["rx.ET1.not_available"] >= 2
    assert status.counters["rx.EEC1.not_available"] >= 100
    assert math.isnan(core.latest_inputs["temp_coolant_engine_out_K"])
    # The last good coolant reading is not what the model sees as a measurement.
    assert before == pytest.approx(85.0 + 273.15)


def test_source_address_filtering(vehicle):
    """EEC1 from another source address (a second engine, a retarder) is not our engine's."""
    core = make_core(vehicle)
    engine = J1939Engine(rpm=1400.0, torque_pct=40.0, coolant_degC=85.0)
    run(core, engine, 12.0)
    impostor = J1939Engine(rpm=3000.0, torque_pct=90.0, coolant_degC=20.0, source_address=0x01)
    frames = impostor.step(10 * MS)
    eec1 = [f for f in frames if j1939_pgn(f.arbitration_id) == 61444]
    assert eec1
    for f in eec1:
        assert not core.on_frame(f, engine.t_ns)
    assert core.counters()["rx.not_input"] == len(eec1)
    assert core.status().inputs["engine_speed_rad_s"] == pytest.approx(1400.0 * math.pi / 30)
    # Any priority of the engine's own EEC1 is still EEC1.
    f = eec1[0]
    mine = can.Message(
        arbitration_id=(f.arbitration_id & ~0xFF & ~(7 << 26)) | (6 << 26) | 0x00,
        is_extended_id=True,
        data=f.data,
    )
    assert core.on_frame(mine, engine.t_ns + MS)
