"""Paced replay onto a bus, like can-utils' canplayer, on an absolute schedule.

Frame ``i`` is due at ``wall_start + (t_i - t_0) / speed``; the player waits for each deadline
with the clock (``idle_until``, absolute) and never sleeps a relative period, so that waiting
errors do not add up: the end of the replay is late by at most one wait error, whatever the
length of the log. Lateness is measured per frame and reported (like openpilot's rate keeper).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from vtms_ecu.recordings.frames import Frame
from vtms_ecu.service.clock import Clock

__all__ = ["PlayStats", "play"]


@dataclass
class PlayStats:
    frames: int = 0
    send_errors: int = 0
    log_span_ns: int = 0  # last minus first frame time in the log
    wall_span_ns: int = 0  # time from the first to the last send, on the clock
    max_late_ns: int = 0  # worst lateness of a send against its deadline
    speed: float = 1.0

    @property
    def drift(self) -> float:
        """Relative error of the replay's duration against the log's at the chosen speed."""
        if not self.log_span_ns:
            return 0.0
        return self.wall_span_ns * self.speed / self.log_span_ns - 1.0


def play(
    frames: Iterable[Frame],
    send: Callable[[Frame], None],
    clock: Clock,
    speed: float = 1.0,
    stop: threading.Event | None = None,
) -> PlayStats:
    """Send ``frames`` through ``send`` at their log times scaled by 1/``speed``.

    ``send`` errors (OSError, python-can's CanError) are counted, not fatal. With a stop event
    set, returns after the frame being waited for.
    """
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed!r}")
    stats = PlayStats(speed=speed)
    first_log: int | None = None
    start_wall = 0
    last_sent = 0
    for frame in frames:
        if stop is not None and stop.is_set():
            break
        if first_log is None:
            first_log = frame.t_ns
            start_wall = clock.now_ns()
        due = start_wall + round((frame.t_ns - first_log) / speed)
        while clock.now_ns() < due:
            clock.idle_until(due, stop)
            if stop is not None and stop.is_set():
                return stats
        now = clock.now_ns()
        stats.max_late_ns = max(stats.max_late_ns, now - due)
        try:
            send(frame)
        except Exception:  # python-can's CanError and OSError: count, keep the schedule
            stats.send_errors += 1
        stats.frames += 1
        last_sent = now
        stats.log_span_ns = frame.t_ns - first_log
    stats.wall_span_ns = last_sent - start_wall
    return stats
