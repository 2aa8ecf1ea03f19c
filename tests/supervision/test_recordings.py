"""The supervision on the measured recordings in ../shared/data (turned into service inputs).

Normal trips raise no input fault; the Seat trip named "Messfehler" (measurement error) has its
coolant-temperature jumps flagged. The tables are read with the replay import presets
(:func:`vtms_ecu.recordings.read_recording`) and sampled at the DBC cycle times the way
:func:`vtms_ecu.recordings.table_frames` does (linear between samples, EngineRunning held).
Each continuous signal is interpolated between the polls where it changed
(:func:`dehold`). The input-only test feeds the pure supervisor with every message at 100 ms
(EngineData's 20 ms would only multiply the frames: timeouts are 10 cycles, every other check
works in physical time) over the first 10 minutes of each trip; the Messfehler test runs the whole
service core (decoder, supervision, observer-corrected model) on E2E frames.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from sv_harness import dbc_setup

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.recordings import read_recording, table_frames
from vtms_ecu.service.core import ServiceCore, supervision_params_for
from vtms_ecu.supervision.supervisor import Supervisor
from vtms_ecu.vehicle import load_vehicle

pytestmark = [pytest.mark.data, pytest.mark.slow]

S = 1_000_000_000
TICK_NS = 100_000_000
WINDOW_S = 600.0
#: Faults of the inputs (not of the model, the loop or a restored state).
INPUT_FAULTS = FaultFlag(
    sum(
        b
        for b in FaultFlag
        if b
        not in (
            FaultFlag.MODEL_DIVERGENCE,
            FaultFlag.MODEL_STATE_INVALID,
            FaultFlag.LOOP_OVERRUN,
            FaultFlag.RESTORED_STATE_UNTRUSTED,
        )
    )
)
SEAT = "kit_seat_leon"
MESSFEHLER = "2017-07-13_Seat_Leon_RT_KA_Stau_Messfehler.csv"
JUMP_AFTER_GAP_S = 141.25  # 32 -> 41 degC, 0.45 s after the logger came back from a 74 s gap
# 2017-07-11 KA_KA_Stau also holds one jump, 77 -> 87 degC at 08:43:32 (1143 s into the trip),
# right after a 604 s logging gap: flagged as well, see test_stau_trip_jump_is_flagged.
STAU = "2017-07-11_Seat_Leon_KA_KA_Stau.csv"
NORMAL_SEAT = (
    "2017-07-27_Seat_Leon_KA_KA_Normal.csv",
    "2017-07-31_Seat_Leon_RT_KA_Normal.csv",
    "2017-08-07_Seat_Leon_RT_KA_Frei_Vollbremsung.csv",
    "2018-02-14_Seat_Leon_RT_S_Normal.csv",
    "2018-02-17_Seat_Leon_RT_BB_Frei.csv",
    "2018-02-26_Seat_Leon_RT_RT_Frei.csv",
    "2018-02-27_Seat_Leon_KA_KA_Normal.csv",
    "2018-03-01_Seat_Leon_RT_S_Normal.csv",
)
CAROBD = tuple(
    f"{n}.csv"
    for n in (
        "drive3 drive8 idle18 idle3 live1 live12 live13 live3 live4 live5 live7 live9".split()
    )
)


CONTINUOUS = (
    "engine_speed_rpm",
    "bmep_bar",
    "vehicle_speed_kmh",
    "ambient_temp_degC",
    "coolant_engine_out_degC",
)


def _read(path: Path):
    preset = "carobd" if path.parent.name == "carobd" else "kit-seat-leon"
    return dehold(read_recording(path, preset, vehicle=load_vehicle()), POLL_S[preset])


#: One OBD-II poll of a PID: ~1.2 Hz in the Seat recordings; carOBD logs a row every 2 s.
POLL_S = {"kit-seat-leon": 0.8, "carobd": 2.0}
#: No row for longer: the logger lost the bus and the service gets no frames (carOBD's slowest
#: polls take 7 s; the Seat outages last 13 s to 10 min).
GAP_S = 8.0


def in_gap(table, t_s: np.ndarray) -> np.ndarray:
    """Which times fall into a logging gap (no row for more than ``GAP_S``)."""
    x = table["time_s"].to_numpy(float)
    k = np.clip(np.searchsorted(x, t_s, side="right") - 1, 0, len(x) - 1)
    nxt = np.minimum(k + 1, len(x) - 1)
    return (x[nxt] - x[k] > GAP_S) & (t_s > x[k]) & (t_s < x[nxt])


def dehold(table, poll_s: float):
    """Undo the forward fill of ~1 Hz OBD polling: a signal that changed at a poll moved over
    the poll interval before it (at most ``poll_s``), not in the 0.1 s after a held value.
    Row-by-row interpolation of held values would turn a hard braking (9 km/h per poll) into a
    step no 100 ms CAN signal shows; a jump between two polls stays a jump."""
    table = table.copy()
    t = table["time_s"].to_numpy(float)
    for name in CONTINUOUS:
        y_all = table[name].to_numpy(float)
        ok = np.isfinite(y_all)  # before its first poll a PID has no value
        tt, y = t[ok], y_all[ok]
        change = np.flatnonzero(np.diff(y) != 0.0) + 1
        gap_ends = tt[1:][np.diff(tt) > GAP_S]
        knots_t = [tt[0]]
        knots_y = [y[0]]
        for i in change.tolist():
            resumed = gap_ends[gap_ends <= tt[i]]
            # Never back into a logging gap: the value before it is all we know.
            start = max(tt[i] - poll_s, knots_t[-1], resumed[-1] if len(resumed) else tt[0])
            if start > knots_t[-1]:
                knots_t.append(start)
                knots_y.append(y[i - 1])
            knots_t.append(tt[i])
            knots_y.append(y[i])
        table[name] = np.where(ok, np.interp(t, knots_t, knots_y), np.nan)
    # OBD-II has no EngineRunning: derive it from the de-held speed as the import does.
    table["engine_running"] = (table["engine_speed_rpm"] >= 400.0).astype(float)
    return table


def supervise_table(table, window_s: float | None = WINDOW_S) -> Supervisor:
    """Feed the pure supervisor with the table's SI inputs, every message at 100 ms."""
    cycles, limits = dbc_setup()
    sup = Supervisor(cycles, limits, supervision_params_for(load_vehicle()))
    t_end = float(table["time_s"].iloc[-1])
    if window_s is not None:
        t_end = min(t_end, window_s)
    t_s = np.arange(0.0, t_end, TICK_NS / S)
    x = table["time_s"].to_numpy(float)

    def column(name: str) -> np.ndarray:
        y = table[name].to_numpy(float)
        ok = np.isfinite(y)
        return np.interp(t_s, x[ok], y[ok])

    held = np.clip(np.searchsorted(x, t_s, side="right") - 1, 0, len(x) - 1)
    speed = column("engine_speed_rpm") * (np.pi / 30.0)
    bmep = column("bmep_bar") * 1e5
    running = table["engine_running"].to_numpy(float)[held] >= 0.5
    vspeed = column("vehicle_speed_kmh") / 3.6
    ambient = column("ambient_temp_degC") + 273.15
    coolant = column("coolant_engine_out_degC") + 273.15
    silent = in_gap(table, t_s)
    for k, t in enumerate(t_s.tolist()):
        t_ns = round(t * S)
        if silent[k]:
            sup.on_tick(t_ns)
            continue
        sup.on_frame(
            "EngineData",
            t_ns,
            True,
            {
                "engine_speed_rad_s": float(speed[k]),
                "bmep_Pa": float(bmep[k]),
                "engine_running": bool(running[k]),
            },
        )
        sup.on_frame(
            "VehicleData",
            t_ns,
            True,
            {"vehicle_speed_m_s": float(vspeed[k]), "temp_ambient_K": float(ambient[k])},
        )
        sup.on_frame(
            "CoolantData",
            t_ns,
            True,
            {
                "temp_coolant_engine_out_K": float(coolant[k]),
                "coolant_pump_duty": None,
                "fan_duty": 0.0,
            },
        )
        sup.on_tick(t_ns)
    return sup


def input_faults(sup: Supervisor) -> dict[str, object]:
    faults = sup.summary()["faults"]
    assert isinstance(faults, dict)
    names = {
        name
        for bit in INPUT_FAULTS
        for name in faults
        if name.lower().replace("_", "") == (bit.name or "").lower().replace("_", "")
    }
    return {name: faults[name] for name in names}


@pytest.mark.parametrize(
    "trip", [f"{SEAT}/{n}" for n in NORMAL_SEAT] + [f"carobd/{n}" for n in CAROBD]
)
def test_normal_trip_raises_no_input_fault(shared_data: Path, trip: str) -> None:
    path = shared_data / trip
    if not path.exists():
        pytest.skip(f"{path} not found")
    assert input_faults(supervise_table(_read(path))) == {}


def test_stau_trip_jump_is_flagged(shared_data: Path) -> None:
    sup = supervise_table(_read(shared_data / SEAT / STAU), window_s=None)
    faults = input_faults(sup)
    assert "CoolantSensorFault" in faults
    record = faults["CoolantSensorFault"]
    assert isinstance(record, dict)
    assert record["occurrences"] == 1
    assert record["first_s"] == pytest.approx(1143.0, abs=3.0)


def test_messfehler_coolant_jumps_flagged_by_the_service(shared_data: Path) -> None:
    table = _read(shared_data / SEAT / MESSFEHLER)
    # The logger lost the bus for 74 s at 67 s; it came back with the stale 32 degC and 0.45 s
    # later 41 degC: the jump. Later gaps (23 s: 47 -> 51, 38 s: -> 58 degC) resume at the new
    # level, plausible after that long. Each gap is a timeout of all three messages.
    table = table[table["time_s"] <= 300.0]
    db = load_database()
    core = ServiceCore(db, load_vehicle())
    flagged: list[float] = []
    next_ns = 0
    logging.getLogger("vtms_ecu").setLevel(logging.ERROR)
    try:
        frames = table_frames(table, db)
        silent = in_gap(table, np.array([f.t_ns / S for f in frames]))
        for frame in (f for f, gap in zip(frames, silent, strict=True) if not gap):
            while next_ns < frame.t_ns:
                core.tick(next_ns)
                if core.status().faults & FaultFlag.COOLANT_SENSOR_FAULT:
                    flagged.append(next_ns / S)
                next_ns += core.period_ns
            core.on_data(frame.arbitration_id, frame.data, frame.t_ns)
    finally:
        logging.getLogger("vtms_ecu").setLevel(logging.NOTSET)
    summary = core.diagnostics()
    faults = summary["faults"]
    assert isinstance(faults, dict)
    sensor = faults["CoolantSensorFault"]
    assert sensor["occurrences"] >= 1  # type: ignore[index]
    t_jump = JUMP_AFTER_GAP_S
    # Flagged within a second of the jump (the 1 s rate window) and held 10 s.
    assert any(t_jump - 0.5 <= t <= t_jump + 1.0 for t in flagged), flagged[:5]
    assert any(t >= t_jump + 9.5 for t in flagged)
    assert {"EngineDataTimeout", "VehicleDataTimeout", "CoolantDataTimeout"} <= set(faults)
