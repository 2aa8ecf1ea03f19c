"""Frames are stamped with their receive timestamp, not when the loop reads them (issue 23, 4):
under a receive backlog old frames must not count as fresh."""

from __future__ import annotations

import math
import threading
import time

import can
import pytest
from service_frames import MS, InputFrames

from vtms_ecu.canio.faults import FaultFlag, ServiceMode
from vtms_ecu.service.clock import FakeClock
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.service.daemon import BusLink, BusSpec, Daemon, ReceiveTime, open_bus

S = 1000 * MS


def test_the_age_of_a_timestamp_is_taken_off_the_monotonic_time() -> None:
    wall = 1_700_000_000 * S
    rx = ReceiveTime(lambda: wall)
    msg = can.Message(timestamp=wall / S - 0.25)  # received 250 ms ago
    assert rx(msg, 10 * S) == 10 * S - 250 * MS
    assert rx.fallbacks == 0


@pytest.mark.parametrize(
    "timestamp_s", [0.0, math.nan, math.inf, 1_700_000_000.0 + 5.0, 1_700_000_000.0 - 3600.0]
)
def test_an_unbelievable_timestamp_falls_back_to_now(timestamp_s) -> None:
    # 0 (no timestamp), NaN, inf, 5 s in the future (a clock step), an hour old (an
    # interface with its own clock): the frame is stamped when read, and counted.
    rx = ReceiveTime(lambda: 1_700_000_000 * S)
    assert rx(can.Message(timestamp=timestamp_s), 10 * S) == 10 * S
    assert rx.fallbacks == 1


def _daemon(db, vehicle, channel: str, receive_time: ReceiveTime | None):
    clock = FakeClock()
    core = ServiceCore(db, vehicle)
    spec = BusSpec("virtual", channel, can_filters=tuple(core.can_filters()))
    link = BusLink(lambda: open_bus(spec), clock, name="test")
    link.open()
    return Daemon(core, link, clock, receive_time=receive_time), clock, link


@pytest.mark.parametrize("backlog_s", [0.0, 0.5])
def test_frames_read_late_on_the_virtual_bus_are_old(db, vehicle, backlog_s) -> None:
    # The virtual bus stamps each frame with the wall clock when it is sent; a wall clock
    # 0.5 s ahead of that is a loop that reads every frame 0.5 s after it arrived.
    channel = f"rx-time-{backlog_s}"
    rx = ReceiveTime(lambda: time.time_ns() + round(backlog_s * S))
    daemon, clock, link = _daemon(db, vehicle, channel, rx)
    sender = can.Bus(interface="virtual", channel=channel)
    try:
        for frame, t_ns in InputFrames(db).nominal(0, 3 * S):
            clock.call_at(t_ns, lambda f=frame: sender.send(f))
        daemon.run(threading.Event(), until_ns=3 * S)
    finally:
        sender.shutdown()
        link.close()
    status = daemon.core.status()
    ages = [a for a in status.input_age_ns.values() if a is not None]
    assert ages and rx.fallbacks == 0
    # Tolerance 100 ms: one input cycle plus the real send-to-read delay of the virtual bus.
    assert min(ages) == pytest.approx(backlog_s * S, abs=100 * MS)
    if backlog_s:
        # Half a second old: every input timed out, nothing published as fresh.
        assert status.faults & FaultFlag.ENGINE_DATA_TIMEOUT
        assert status.mode is not ServiceMode.NORMAL
    else:
        assert status.mode is ServiceMode.NORMAL


def test_receive_times_never_go_backwards() -> None:
    wall = [1_700_000_000 * S]
    rx = ReceiveTime(lambda: wall[0])
    first = rx(can.Message(timestamp=wall[0] / S - 0.100), 10 * S)
    wall[0] += 1000  # the next frame stamped 2 us earlier relative to the clock reads
    second = rx(can.Message(timestamp=wall[0] / S - 0.100002), 10 * S)
    assert second == first
