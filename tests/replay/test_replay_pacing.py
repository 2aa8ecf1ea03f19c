"""Paced replay onto a bus: an absolute schedule that does not drift, shown on fake clocks."""

from __future__ import annotations

import threading

import can
import numpy as np
import pytest

from vtms_ecu.recordings import Frame
from vtms_ecu.replay import play
from vtms_ecu.service.clock import FakeClock

S = 1_000_000_000


class SloppyClock(FakeClock):
    """A fake clock whose waits overshoot like a real sleep: 0.05 .. 2 ms late, every time."""

    def __init__(self, seed: int = 3) -> None:
        super().__init__()
        self._rng = np.random.default_rng(seed)

    def idle_until(self, deadline_ns: int, stop: threading.Event | None = None) -> None:
        late = int(self._rng.uniform(50_000, 2_000_000))
        self.advance(max(deadline_ns - self.now_ns(), 0) + late)


def ten_minutes(step_ms: int = 10) -> list[Frame]:
    return [Frame(i * step_ms * 1_000_000, 0x100, bytes(8)) for i in range(600_000 // step_ms + 1)]


def test_fake_clock_schedule_is_exact():
    clock = FakeClock(start_ns=123)
    times = []
    stats = play(ten_minutes(), lambda f: times.append(clock.now_ns()), clock, speed=1.0)
    assert stats.frames == 60_001
    assert times == [123 + i * 10_000_000 for i in range(60_001)]
    assert stats.wall_span_ns == stats.log_span_ns == 600 * S
    assert stats.drift == 0.0


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_late_waits_do_not_add_up(speed):
    # Each wait overshoots by up to 2 ms (a naive sleep(period) would end ~10 min * 0.1 late);
    # on the absolute schedule the end is late by one overshoot at most.
    clock = SloppyClock()
    stats = play(ten_minutes(), lambda f: None, clock, speed=speed)
    assert abs(stats.drift) < 1e-3  # the bound: within 0.1 % of the log's duration
    assert stats.wall_span_ns - round(600 * S / speed) <= 2_000_000
    assert stats.max_late_ns <= 2_000_000


def test_speed_scales_the_schedule_and_send_errors_are_counted():
    clock = FakeClock()
    sent = []

    def send(frame):
        if frame.t_ns == 20_000_000:
            raise can.CanError("tx buffer full")
        sent.append(clock.now_ns())

    frames = [Frame(t, 0x100, bytes(8)) for t in (0, 10_000_000, 20_000_000, 30_000_000)]
    stats = play(frames, send, clock, speed=2.0)
    assert sent == [0, 5_000_000, 15_000_000]
    assert stats.send_errors == 1 and stats.frames == 4
    with pytest.raises(ValueError):
        play(frames, send, clock, speed=0)


def test_onto_a_virtual_bus_from_the_cli(tmp_path, capsys):
    from vtms_ecu.cli.main import main
    from vtms_ecu.recordings import write_log

    log = tmp_path / "short.log"
    # 5 frames 1 ms apart at speed 100: the test waits 40 us, it asserts what arrived.
    write_log(log, [Frame(i * 1_000_000, 0x100 + i, bytes([i] * 8)) for i in range(5)])
    rx = can.Bus(interface="virtual", channel="vtms-replay-cli")
    try:
        rc = main(
            [
                "replay",
                str(log),
                "--to-bus",
                "--interface",
                "virtual",
                "--channel",
                "vtms-replay-cli",
                "--speed",
                "100",
            ]
        )
        got = []
        while (msg := rx.recv(0.0)) is not None:
            got.append((msg.arbitration_id, bytes(msg.data), msg.is_extended_id))
    finally:
        rx.shutdown()
    assert rc == 0
    assert got == [(0x100 + i, bytes([i] * 8), False) for i in range(5)]
    assert "sent 5 frames" in capsys.readouterr().out
