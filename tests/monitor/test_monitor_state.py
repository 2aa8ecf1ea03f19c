"""The monitor's picture of the bus, from frames encoded as the service encodes them."""

from __future__ import annotations

import itertools
import math

import cantools
import pytest

from vtms_ecu.canio.codec import make_encoder
from vtms_ecu.canio.dbc import default_dbc_path, load_database
from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.monitor import OutputMonitor, plain_line, screen, sparkline
from vtms_ecu.monitor.render import SPARK

S = 1_000_000_000
TEMPS = {
    "StagnantCoolantTemp": 88.5,
    "ValveBridgeTemp": 134.2,
    "CoolantTempEngineOutModel": 88.4,
    "OilTempModel": 95.6,
}
STATUS = {
    "StagnantCoolantTempQual": 0,
    "ValveBridgeTempQual": 1,
    "CoolantTempEngineOutModelQual": 2,
    "OilTempModelQual": 1,
    "ServiceMode": 2,
    "FaultFlags": int(FaultFlag.COOLANT_SENSOR_FAULT | FaultFlag.LOOP_OVERRUN),
    "LoopLag": 0.3,
}
# A message the monitor has never heard of beside the contract's VirtualTempSigma: one sigma
# that belongs to no temperature (name and layout of this test's own).
SIGMA_MESSAGE = """
BO_ 801 ObserverSigma: 8 VTMS
 SG_ ObserverSigma_CRC : 0|8@1+ (1,0) [0|255] "" VehicleECU
 SG_ ObserverSigma_Counter : 8|4@1+ (1,0) [0|14] "" VehicleECU
 SG_ HeatBiasSigma : 32|8@1+ (0.01,0) [0|2.55] "" VehicleECU
"""


@pytest.fixture(scope="module")
def db():
    return load_database()


@pytest.fixture(scope="module")
def sigma_db():
    text = default_dbc_path().read_text()
    head, sep, tail = text.partition("\n\n\nCM_ ")
    text = head + "\n" + SIGMA_MESSAGE + sep + tail
    text = text.replace(
        'BA_ "E2EDataID" BO_ 784 4880;',
        'BA_ "E2EDataID" BO_ 784 4880;\nBA_ "GenMsgCycleTime" BO_ 801 100;\n'
        'BA_ "E2EDataID" BO_ 801 4897;',
    )
    return cantools.database.load_string(text, database_format="dbc")


def feed_for(monitor, db, seconds, temps=TEMPS, status=STATUS, t0=0, extra=None):
    """Frames at the contract's 100 ms cycle from t0 for ``seconds``; returns the end time."""
    encoders = {name: make_encoder(db, name) for name in ("VirtualTemps", "VirtualTempStatus")}
    values = {"VirtualTemps": temps, "VirtualTempStatus": status, **(extra or {})}
    for name in extra or {}:
        encoders[name] = make_encoder(db, name)
    t = t0
    for _ in range(round(seconds * 10)):
        for name, encoder in encoders.items():
            v = values[name](t) if callable(values[name]) else values[name]
            assert monitor.feed(encoder.frame_id, encoder.encode(v), t)
        t += S // 10
    return t - S // 10


def test_values_qualifiers_mode_and_faults_by_their_dbc_names(db) -> None:
    monitor = OutputMonitor(db)
    t = feed_for(monitor, db, 2.0)
    snap = monitor.snapshot(t)
    rows = {row.name: row for row in snap.temps}
    assert list(rows) == list(TEMPS)
    for name, value in TEMPS.items():
        assert rows[name].value == pytest.approx(value, abs=0.05)  # 0.1 K per bit
        assert rows[name].unit == "degC"
    assert rows["StagnantCoolantTemp"].qualifier == "Valid"
    assert rows["ValveBridgeTemp"].qualifier == "Degraded"
    assert rows["CoolantTempEngineOutModel"].qualifier == "Substitute"
    assert rows["OilTempModel"].qualifier == "Degraded"  # its own OilTempModelQual
    assert rows["ValveBridgeTemp"].sigma is None  # this DBC has no sigma signals
    assert snap.mode == "Degraded"
    assert snap.faults == ("CoolantSensorFault", "LoopOverrun")
    other = {s.name: s for s in snap.signals}
    assert set(other) == {"ServiceMode", "FaultFlags", "LoopLag"}
    assert other["LoopLag"].value == pytest.approx(0.3)
    messages = {m.name: m for m in snap.messages}
    assert messages["VirtualTemps"].rate_hz == pytest.approx(10.0, rel=0.05)
    assert messages["VirtualTemps"].expected_hz == 10.0
    assert messages["VirtualTemps"].used == 20 and not messages["VirtualTemps"].stale


def test_rejected_frames_are_counted_by_cause_and_never_shown(db) -> None:
    monitor = OutputMonitor(db)
    t = feed_for(monitor, db, 1.0)
    temps = make_encoder(db, "VirtualTemps")
    good = temps.encode({**TEMPS, "ValveBridgeTemp": 500.0})
    bad_crc = bytes([good[0] ^ 0xFF, *good[1:]])
    assert not monitor.feed(temps.frame_id, bad_crc, t + S // 10)
    assert not monitor.feed(temps.frame_id, good[:7], t + S // 10)  # short frame
    snap = monitor.snapshot(t + S // 10)
    row = {m.name: m for m in snap.messages}["VirtualTemps"]
    assert row.rejected == {"wrong_crc": 1, "wrong_length": 1}
    assert snap.rejected == 2
    assert {r.name: r.value for r in snap.temps}["ValveBridgeTemp"] == pytest.approx(134.2)


def test_a_silent_bus_makes_the_values_stale(db) -> None:
    monitor = OutputMonitor(db)
    t = feed_for(monitor, db, 1.0)
    assert monitor.snapshot(t + S).temps[0].value is not None  # 10 cycles: still fresh
    snap = monitor.snapshot(t + S + S // 10)
    assert all(row.value is None for row in snap.temps)
    assert all(m.stale for m in snap.messages)
    assert snap.mode is None
    assert "StagnantCoolantTemp=--degC" in plain_line(snap)


def test_history_holds_the_last_minutes_one_sample_a_period(db) -> None:
    monitor = OutputMonitor(db, history_s=60.0, history_period_s=1.0)

    def rising(t):
        return {**TEMPS, "OilTempModel": 20.0 + t / S}

    t = feed_for(monitor, db, 90.0, temps=rising)
    history = {r.name: r.history for r in monitor.snapshot(t).temps}["OilTempModel"]
    assert len(history) == 60
    # Sampled at each whole second from the frames before it: at 89 s the frame of 88.9 s.
    assert history[-1] == pytest.approx(20.0 + 88.9, abs=0.05)  # 0.1 K per bit
    assert all(b > a for a, b in itertools.pairwise(history))
    line = sparkline(history, 30)
    assert line[0] == SPARK[0] and line[-1] == SPARK[-1]
    assert list(line) == sorted(line, key=SPARK.index)


def test_sigma_signals_show_beside_their_temperature_and_unknown_ones_by_name(sigma_db) -> None:
    monitor = OutputMonitor(sigma_db)
    sigmas = {
        "StagnantCoolantTempSigma": 0.4,
        "ValveBridgeTempSigma": 2.1,
        "CoolantTempEngineOutModelSigma": 0.9,
        "OilTempModelSigma": 3.3,
    }
    extra = {"VirtualTempSigma": sigmas, "ObserverSigma": {"HeatBiasSigma": 0.05}}
    t = feed_for(monitor, sigma_db, 1.0, extra=extra)
    snap = monitor.snapshot(t)
    rows = {r.name: r for r in snap.temps}
    assert rows["StagnantCoolantTemp"].sigma == pytest.approx(0.4)
    assert rows["ValveBridgeTemp"].sigma == pytest.approx(2.1)
    assert rows["ValveBridgeTemp"].sigma_unit == "K"
    assert rows["OilTempModel"].sigma == pytest.approx(3.3)
    assert {s.name: s.value for s in snap.signals}["HeatBiasSigma"] == pytest.approx(0.05)
    assert "VirtualTempSigma" in {m.name for m in snap.messages}
    lines = screen(snap, 120, 40)
    assert any(line.startswith("ValveBridgeTemp") and "± 2.1" in line for line in lines)
    assert any("HeatBiasSigma" in line for line in lines)
    assert "ValveBridgeTemp=134.2degC/Degraded±2.1" in plain_line(snap)


@pytest.mark.parametrize("size", [(80, 24), (120, 40), (200, 60), (40, 10), (20, 3)])
def test_the_screen_fits_the_terminal(db, size) -> None:
    width, height = size
    monitor = OutputMonitor(db)
    snap = monitor.snapshot(feed_for(monitor, db, 5.0))
    log = [f" INFO line {i} " + "x" * 300 for i in range(100)]
    lines = screen(snap, width, height, header=["a header line " * 30], log_lines=log)
    assert len(lines) <= height
    assert all(len(line) <= width - 1 for line in lines)
    assert lines[0].startswith("vtms-ecu monitor"[: width - 1])
    if height >= 24:  # room for everything: every temperature and the newest log lines
        assert all(any(line.startswith(n) for line in lines) for n in TEMPS)
        assert lines[-1].startswith(" INFO line 99")


def test_sparkline_gaps_and_flat_lines() -> None:
    assert sparkline([], 5) == " " * 5
    assert sparkline([math.nan, 1.0, 2.0], 3) == " " + SPARK[0] + SPARK[-1]
    assert sparkline([5.0] * 10, 4) == SPARK[0] * 4
    assert len(sparkline(list(range(1000)), 17)) == 17
