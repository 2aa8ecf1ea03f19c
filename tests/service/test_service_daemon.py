"""The daemon loop on python-can's virtual bus with a fake clock: no sleeps, no wall time."""

from __future__ import annotations

import itertools
import os
import socket
import threading

import can
import pytest
from can.interfaces.virtual import VirtualBus
from service_frames import MS, WARM, InputFrames

from vtms_ecu.canio.dbc import OUTPUT_MESSAGES
from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.service.clock import FakeClock
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.service.daemon import (
    SEND_FAILURES_BEFORE_REOPEN,
    BusLink,
    BusSpec,
    Daemon,
    open_bus,
)
from vtms_ecu.service.notify import Notifier

S = 1000 * MS
_channels = itertools.count()


class Rig:
    """A daemon on a private virtual channel, a vehicle bus that sends the inputs as clock
    events, and a listener (an independent client) that records what is published."""

    def __init__(self, db, vehicle, factory=None, notifier=None) -> None:
        self.channel = f"vtms-daemon-{next(_channels)}"
        self.clock = FakeClock()
        self.db = db
        self.core = ServiceCore(db, vehicle)
        spec = BusSpec("virtual", self.channel, can_filters=tuple(self.core.can_filters()))
        if factory is None:
            factory = lambda: open_bus(spec)  # noqa: E731
        else:
            factory = factory(spec)
        self.link = BusLink(factory, self.clock, name="test")
        self.link.open()
        self.vehicle_bus = can.Bus(interface="virtual", channel=self.channel)
        self.listener = can.Bus(interface="virtual", channel=self.channel)
        self.inputs = InputFrames(db)
        self.ticks: list[tuple[int, int]] = []
        self.daemon = Daemon(
            self.core,
            self.link,
            self.clock,
            notifier=notifier,
            on_tick=lambda sched, start: self.ticks.append((sched, start)),
        )
        self.stop = threading.Event()

    def schedule_nominal(self, t0_ns: int, t1_ns: int, skip=(), values=None) -> None:
        for frame, t_ns in self.inputs.nominal(t0_ns, t1_ns, skip=skip, values=values):
            self.clock.call_at(t_ns, lambda f=frame: self.vehicle_bus.send(f))

    def send_at(self, t_ns: int, frame: can.Message) -> None:
        self.clock.call_at(t_ns, lambda: self.vehicle_bus.send(frame))

    def run(self, until_ns: int) -> int:
        return self.daemon.run(self.stop, until_ns=until_ns)

    def published(self) -> list[tuple[str, dict]]:
        out = []
        while (msg := self.listener.recv(0.0)) is not None:
            message = self.db.get_message_by_frame_id(msg.arbitration_id)
            if message.name.startswith("Virtual"):
                out.append((message.name, message.decode(msg.data, decode_choices=False)))
        return out

    def close(self) -> None:
        self.vehicle_bus.shutdown()
        self.listener.shutdown()
        self.link.close()


@pytest.fixture
def rig(db, vehicle):
    r = Rig(db, vehicle)
    yield r
    r.close()


def test_ticks_on_absolute_deadlines_and_outputs_every_cycle(rig) -> None:
    rig.schedule_nominal(0, 2 * S)
    assert rig.run(2 * S) == 0
    scheduled = [s for s, _ in rig.ticks]
    assert scheduled == list(range(0, 2 * S, 100 * MS))
    assert all(start == sched for sched, start in rig.ticks)  # the fake clock is never late
    published = rig.published()
    for name in OUTPUT_MESSAGES:
        assert sum(1 for n, _ in published if n == name) == 20
    counters = rig.daemon.all_counters()
    assert counters["rx.used"] == 100 + 20 + 20  # 2 s of EngineData, VehicleData, CoolantData
    assert counters["bus.sent"] == 20 * len(OUTPUT_MESSAGES)
    status = [v for n, v in published if n == "VirtualTempStatus"][-1]
    assert status["ServiceMode"] == 1  # Normal
    assert status["FaultFlags"] == 0


def test_bad_frames_on_the_bus_are_ignored_and_counted(rig) -> None:
    rig.schedule_nominal(0, 1 * S)
    bad = rig.inputs.frame("CoolantData", CoolantTempEngineOut=150.0)
    data = bytearray(bad.data)
    data[0] ^= 0xFF
    bad.data = data
    rig.send_at(505 * MS, bad)
    rig.run(1 * S)
    counters = rig.daemon.all_counters()
    assert counters["rx.CoolantData.wrong_crc"] == 1
    assert counters["rx.rejected"] == 1
    assert rig.core.status().inputs["fan_duty"] == 0.0


def test_unrelated_ids_are_filtered_before_the_core(rig) -> None:
    rig.schedule_nominal(0, 1 * S)
    for k in range(50):
        rig.send_at(k * 10 * MS + 1, can.Message(arbitration_id=0x7AB, is_extended_id=False))
    rig.run(1 * S)
    counters = rig.daemon.all_counters()
    assert counters["rx.not_input"] == 0  # the receive filter kept them out of the core
    assert counters["rx.used"] == 70


def test_stop_event_ends_the_loop_and_runs_stop_hooks(rig) -> None:
    rig.schedule_nominal(0, 10 * S)
    stopped = []
    rig.daemon.add_tick_hook(lambda core, t: rig.stop.set() if t >= 500 * MS else None)
    rig.daemon.add_stop_hook(lambda core, t: stopped.append((core.mode, t)))
    assert rig.run(10 * S) == 0
    assert rig.ticks[-1][0] == 500 * MS
    assert len(stopped) == 1
    assert rig.link.bus is None  # closed


def test_a_failing_hook_is_counted_not_fatal(rig) -> None:
    def broken(core, t_ns):
        raise RuntimeError("hook bug")

    rig.daemon.add_tick_hook(broken)
    rig.schedule_nominal(0, 1 * S)
    assert rig.run(1 * S) == 0
    assert rig.daemon.counters["loop.hook_errors"] == 10


def test_late_tick_skips_deadlines_counts_misses_and_flags_overrun(rig) -> None:
    rig.schedule_nominal(0, 3 * S)
    # The tick at 1 s takes 350 ms: the deadlines at 1.1, 1.2, 1.3 s are lost.
    rig.daemon.add_tick_hook(lambda core, t: rig.clock.advance(350 * MS) if t == 1 * S else None)
    rig.run(3 * S)
    counters = rig.daemon.all_counters()
    assert counters["loop.deadline_missed"] == 1  # one overrun, however many deadlines it cost
    assert counters["loop.skipped_ticks"] == 2  # 1.1 and 1.2 s; 1.3 s runs 50 ms late
    late = [(s, st) for s, st in rig.ticks if st > s]
    assert late == [(1300 * MS, 1350 * MS)]
    status = [v for n, v in rig.published() if n == "VirtualTempStatus"]
    assert any(v["FaultFlags"] & FaultFlag.LOOP_OVERRUN for v in status)
    assert any(v["LoopLag"] == pytest.approx(50.0) for v in status)


def test_waking_up_late_skips_and_counts_one_miss(rig) -> None:
    rig.schedule_nominal(0, 3 * S)
    # The process is suspended for 300 ms while it waits between two ticks.
    rig.clock.call_at(1 * S + 50 * MS, lambda: rig.clock.advance(300 * MS))
    rig.run(3 * S)
    counters = rig.daemon.all_counters()
    assert counters["loop.deadline_missed"] == 1
    assert counters["loop.skipped_ticks"] == 2  # 1.1 and 1.2 s; 1.3 s runs at 1.35 s
    assert (1300 * MS, 1350 * MS) in rig.ticks
    assert counters["tick.count"] == 30 - 2


class FlakyBus(VirtualBus):
    """A virtual bus whose send or receive fails on request: fault injection."""

    fail_send = False
    fail_recv = False

    def send(self, msg, timeout=None):
        if FlakyBus.fail_send:
            raise can.CanOperationError("No buffer space available", error_code=105)
        super().send(msg, timeout)

    def _recv_internal(self, timeout):
        if FlakyBus.fail_recv:
            raise can.CanOperationError("Network is down", error_code=100)
        return super()._recv_internal(timeout)

    def _matches_filters(self, msg):
        # As on SocketCAN, error frames are not subject to the ID filters.
        return msg.is_error_frame or super()._matches_filters(msg)


class FlakyFactory:
    refuse = False

    def __call__(self, spec: BusSpec):
        def open_flaky():
            if self.refuse:
                raise can.CanOperationError("interface down")
            return FlakyBus(channel=spec.channel, can_filters=list(spec.can_filters))

        return open_flaky


@pytest.fixture
def flaky(db, vehicle):
    FlakyBus.fail_send = FlakyBus.fail_recv = False
    factory = FlakyFactory()
    r = Rig(db, vehicle, factory=factory)
    r.factory = factory
    yield r
    FlakyBus.fail_send = FlakyBus.fail_recv = False
    r.close()


def test_send_errors_are_survived_then_the_bus_is_reopened(flaky) -> None:
    flaky.schedule_nominal(0, 5 * S)

    def faults(core, t_ns):
        FlakyBus.fail_send = 1 * S <= t_ns < 2 * S + 100 * MS

    flaky.daemon.add_tick_hook(faults)
    assert flaky.run(5 * S) == 0
    counters = flaky.daemon.all_counters()
    assert counters["bus.send_errors"] >= SEND_FAILURES_BEFORE_REOPEN
    assert counters["bus.reopens"] >= 1
    assert counters["tick.count"] == 50  # the loop never stopped
    assert counters["bus.sent"] > 0
    assert flaky.published()[-1][0].startswith("Virtual")  # publishing again at the end


def test_receive_error_closes_and_reopens_with_backoff(flaky) -> None:
    flaky.schedule_nominal(0, 6 * S)

    def faults(core, t_ns):
        FlakyBus.fail_recv = t_ns == 1 * S  # one receive fails
        flaky.factory.refuse = 1 * S <= t_ns < 2 * S  # and the bus stays down for a while

    flaky.daemon.add_tick_hook(faults)
    assert flaky.run(6 * S) == 0
    counters = flaky.daemon.all_counters()
    assert counters["bus.recv_errors"] == 1
    # Retries at 1.1, 1.3 and 1.7 s fail (back-off 0.1, 0.2, 0.4 s), 2.5 s succeeds.
    assert counters["bus.open_errors"] == 3
    assert counters["bus.reopens"] == 1
    assert counters["tick.count"] == 60
    # Inputs timed out while the bus was down; they came back after the reopen.
    status = [v for n, v in flaky.published() if n == "VirtualTempStatus"]
    assert status[-1]["FaultFlags"] & FaultFlag.ENGINE_DATA_TIMEOUT == 0


def test_bus_off_error_frame_reopens_the_bus(flaky) -> None:
    flaky.schedule_nominal(0, 2 * S)
    error = can.Message(is_error_frame=True, arbitration_id=0x40, is_extended_id=False)
    flaky.send_at(1 * S + 1, error)
    flaky.run(2 * S)
    counters = flaky.daemon.all_counters()
    assert counters["bus.bus_off"] == 1
    assert counters["bus.reopens"] == 1


def _datagrams(sock: socket.socket) -> list[str]:
    sock.setblocking(False)
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
def test_systemd_ready_watchdog_stopping(db, vehicle, tmp_path, abstract) -> None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"vtms-notify-test-{os.getpid()}-{next(_channels)}"
        sock.bind("\0" + name)
        address = "@" + name
    else:
        address = str(tmp_path / "notify.sock")
        sock.bind(address)
    env = {"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "1000000"}  # ping every 0.5 s
    r = Rig(db, vehicle, notifier=Notifier(env))
    try:
        r.schedule_nominal(0, 2 * S)
        r.run(2 * S)
    finally:
        r.close()
    messages = _datagrams(sock)
    sock.close()
    assert messages[0].startswith("READY=1")
    assert messages[-1] == "STOPPING=1"
    # Pings at 0, 0.5, 1.0, 1.5 s of the 2 s run (half the watchdog interval).
    assert messages.count("WATCHDOG=1") == 4


def test_notifier_without_socket_does_nothing() -> None:
    n = Notifier({})
    assert not n.enabled
    assert not n.ready()
    assert not n.watchdog(0)
    missing = Notifier({"NOTIFY_SOCKET": "/nonexistent/sock"})
    assert missing.ready() is False
    missing.close()


def test_status_line_every_minute(rig, caplog) -> None:
    caplog.set_level("INFO", logger="vtms_ecu.service.daemon")
    rig.schedule_nominal(0, 61 * S, values=WARM)
    rig.run(61 * S)
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("status ")]
    assert len(lines) == 1
    assert "mode=NORMAL faults=0x0000" in lines[0]
    # 60 s of 70 frames/s: the frames sent at 60 s itself are read after that tick (the loop
    # ticks as soon as the deadline has come).
    assert "rx_used=4200" in lines[0]
