"""OBD-II polling: the daemon's loop asks a simulated ECU over ISO-TP on python-can's
virtual bus (can-isotp on both sides), tolerant of unsupported PIDs and bad answers."""

from __future__ import annotations

import itertools
import math
import threading

import can
import pytest

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.obd import ObdPoller, ObdSpec, parse_response, supported_from_bitmap
from vtms_ecu.inputmap import load_input_map
from vtms_ecu.service.clock import MonotonicClock
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.service.daemon import BusLink, BusSpec, Daemon, open_bus
from vtms_ecu.service.obd_sim import ObdEcu
from vtms_ecu.vehicle import load_vehicle

_channels = itertools.count()
S = 1_000_000_000


def test_responses_parse_by_the_j1979_formulas():
    readings, complete = parse_response(bytes([0x41, 0x0C, 0x1A, 0xF8, 0x05, 0x7B, 0x0D, 0x32]))
    assert complete
    by_pid = {r.pid: r.value for r in readings}
    assert by_pid[0x0C] == pytest.approx(1726.0 * 2 * math.pi / 60)  # (256A+B)/4 rpm
    assert by_pid[0x05] == pytest.approx(83.0 + 273.15)  # A-40 degC
    assert by_pid[0x0D] == pytest.approx(50 / 3.6)
    # A PID of unknown length ends the parse (the readings before it stand).
    readings, complete = parse_response(bytes([0x41, 0x0D, 0x32, 0x99, 0x01]))
    assert not complete and [r.pid for r in readings] == [0x0D]
    assert parse_response(bytes([0x7F, 0x01, 0x12])) == ([], False)
    assert supported_from_bitmap(0x00, 0x18000001) == {0x04, 0x05, 0x20}


def test_isotp_frames_out_of_sequence_are_counted_and_dropped():
    poller = ObdPoller(ObdSpec(pids=(0x0C, 0x0D)))
    first = bytes([0x10, 0x0B, 0x41, 0x0C, 0x1A, 0xF8, 0x0D, 0x32])  # 11 bytes follow
    assert poller.on_frame(0x7E8, first, 0, False) == []
    wrong = bytes([0x22, 0x05, 0x7B, 0x04, 0x80, 0xAA, 0xAA, 0xAA])  # sequence 2, not 1
    assert poller.on_frame(0x7E8, wrong, 1, False) == []
    assert poller.counters["obd.isotp_errors"] >= 1
    assert poller.due(2)[0].data[:1] == bytes([0x30])  # the flow control went out for FF
    # The next answer is whole again.
    single = bytes([0x04, 0x41, 0x0D, 0x32, 0x00, 0xAA, 0xAA, 0xAA])
    (reading,) = poller.on_frame(0x7E8, single, 3, False)
    assert reading.pid == 0x0D


def run_daemon(ecu_kwargs: dict, seconds: float):
    """The daemon (its own loop, the monotonic clock) and the ECU on one virtual channel."""
    channel = f"vtms-obd-{next(_channels)}"
    db = load_database()
    core = ServiceCore(db, load_vehicle(), inputs=load_input_map("obd2", db))
    clock = MonotonicClock()
    spec = BusSpec("virtual", channel, can_filters=tuple(core.can_filters()))
    link = BusLink(lambda: open_bus(spec), clock, name=spec.describe())
    link.open()
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    ecu = ObdEcu(ecu_bus, **ecu_kwargs)
    try:
        daemon = Daemon(core, link, clock)
        stop = threading.Event()
        daemon.run(stop, until_ns=clock.now_ns() + round(seconds * S))
    finally:
        ecu.stop()
        ecu_bus.shutdown()
    return core, ecu


def test_the_daemon_polls_the_supported_pids_and_flags_the_missing_one():
    core, ecu = run_daemon({}, 4.0)
    c = core.counters()
    # Discovery (0x00) then one request of the four supported mapped PIDs at 5 Hz; the
    # unsupported ambient PID 0x46 is never asked for.
    assert c["obd.unsupported"] == 1
    assert c["obd.pid.46"] == 0
    for pid in ("0C", "0D", "04", "05"):
        assert c[f"obd.pid.{pid}"] >= 15, c  # 5 Hz over ~3.8 s, less a slow start
    assert c["obd.missing"] == 0 and c["obd.isotp_errors"] == 0
    status = core.status()
    assert status.inputs["engine_speed_rad_s"] == pytest.approx(2000 * math.pi / 30)
    assert "temp_ambient_K" in status.substituted  # no ambient PID on this car
    assert status.mode.name == "DEGRADED"
    assert ecu.requests == c["obd.requests"]


def test_dropped_slow_and_single_pid_answers():
    core, _ = run_daemon({"drop_every": 4}, 3.0)
    c = core.counters()
    assert c["obd.missing"] >= 3  # every fourth request
    assert c["obd.pid.0C"] >= 8
    core, _ = run_daemon({"slow_ms": 150.0}, 3.0)  # beyond the 100 ms answer timeout
    c = core.counters()
    assert c["obd.missing"] >= 3 and c["obd.late"] >= 3
    assert c["obd.pid.0C"] >= 3  # late answers are still used
    core, _ = run_daemon({"single_pid": True}, 3.0)
    c = core.counters()
    # After two partial answers the poller asks one PID at a time: every PID comes.
    for pid in ("0C", "0D", "04", "05"):
        assert c[f"obd.pid.{pid}"] >= 3, c


def test_a_recorded_obd_session_replays_to_the_live_results(tmp_path):
    """A candump-format log of the live poll (requests, ISO-TP answers, the daemon's outputs)
    replays through the same map to the outputs the daemon published."""
    from vtms_ecu.replay import replay

    channel = f"vtms-obd-{next(_channels)}"
    log = tmp_path / "session.log"
    recorder_bus = can.Bus(interface="virtual", channel=channel)
    recorder = can.Notifier(recorder_bus, [can.Logger(str(log))])
    db = load_database()
    core = ServiceCore(db, load_vehicle(), inputs=load_input_map("obd2", db))
    clock = MonotonicClock()
    spec = BusSpec("virtual", channel, can_filters=tuple(core.can_filters()))
    link = BusLink(lambda: open_bus(spec), clock, name=spec.describe())
    link.open()
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    ecu = ObdEcu(ecu_bus, values={0x0C: 1800 * 4, 0x0D: 40, 0x04: 120, 0x05: 60 + 40})
    try:
        Daemon(core, link, clock).run(threading.Event(), until_ns=clock.now_ns() + 6 * S)
    finally:
        ecu.stop()
        ecu_bus.shutdown()
        recorder.stop()
        for listener in recorder.listeners:
            listener.stop()
        recorder_bus.shutdown()
    result = replay([log], ServiceCore(db, load_vehicle(), inputs=load_input_map("obd2", db)))
    temps = db.get_message_by_name("VirtualTemps")
    live = [
        temps.decode(bytes(m.data))
        for m in can.LogReader(str(log))
        if m.arbitration_id == temps.frame_id
    ]
    table = result.table
    assert len(table) == pytest.approx(len(live), abs=1)
    n = min(len(live), len(table))
    assert n >= 50
    # The replay's ticks fall on the live run's (the first output frame's time); the frames'
    # times in the log are the logger's, a few microseconds after the daemon's own reading of
    # the clock: a frame that close to a tick could land on the other side of it. So the
    # published temperatures agree to the 0.1 K resolution of the DBC on most ticks, and
    # everywhere within two steps.
    diffs = [abs(live[k]["ValveBridgeTemp"] - table["ValveBridgeTemp"].iloc[k]) for k in range(n)]
    assert max(diffs) <= 0.2 + 1e-9, max(diffs)
    assert sum(d < 1e-9 for d in diffs) >= 0.9 * n
    assert result.counters["obd.pid.0C"] == core.counters()["obd.pid.0C"]
